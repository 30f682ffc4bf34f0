"""The plant side: a deterministic kinematic simulator for the paper's experiments (and the MuJoCo plant service)."""
