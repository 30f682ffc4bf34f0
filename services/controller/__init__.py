"""The FASM controller service: robot state, obstacle estimates and the reference in, joint velocities out."""
