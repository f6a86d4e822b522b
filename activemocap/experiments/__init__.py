"""Experiments that replay the paper's evaluation in simulation (teleportation; flight elsewhere)."""
