"""ReKep-style baseline: constraint programs, the sub-goal and path solvers, the stage machine."""
