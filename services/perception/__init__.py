"""Obstacle perception for a real cell: `fasm obstacles` plays a scenario's obstacles as phantom measurements."""
