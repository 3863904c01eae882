"""Batched PPO: env contract, vector envs, rollout storage, algorithm, runner."""
