"""FASM: flexible active safety motion control, a CBF-guided MPC for robot arms among moving obstacles."""

__version__ = "0.1.0"
