"""An IKER-style baseline (Patel et al. 2025): keypoint reward programs, PPO per stage in a
domain-randomised training world, staged execution with re-issue (docs/baselines-iker.md)."""
