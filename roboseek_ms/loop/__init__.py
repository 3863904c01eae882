"""The RoboSeek method end to end, above cem, rl and execute: the prior in the sim world, refining
every step of a task, the pipeline from captures to an attention file, and their commands."""
