"""The paper's "Embodied-R1 + motion planner" baseline."""
