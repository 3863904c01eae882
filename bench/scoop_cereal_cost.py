"""The cereal's cost per control step in RoboSeek-ScoopCereal-v1 (Gen3, one CPU env, library world).

Prints the mean ms of ``env.step`` (i) with the arm still (zero delta action) over the settled
fill, 150 pieces against the same scene with no cereal (``GranularSpec(count=0)``), and (ii) over
whole episodes of the privileged scripted solution (ground-truth keypoints, IK reacher; a
measurement of the task, never a method), where the spoon works in the pile. Medians over seeds;
these machines are shared and noisy.

    python bench/scoop_cereal_cost.py [--steps 200] [--seeds 3] [--report cost.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.tasks.kinova_gen3.scoop_cereal import CEREAL, ENV_ID
from roboseek_ms.utils.io import save_atomic


def make(count: int):
    return gym.make(ENV_ID, robot_uids="kinova_gen3", obs_mode="state_dict", world="library", sim_backend="physx_cpu",
                    cereal=dataclasses.replace(CEREAL, count=count))


def at_rest_ms(count: int, steps: int, seed: int) -> tuple[float, float, float]:
    """(ms per env.step, per get_state_dict, per set_state_dict) with the arm still."""
    env = make(count)
    try:
        u = env.unwrapped
        env.reset(seed=seed)
        a = torch.zeros(env.action_space.shape)
        for _ in range(10):
            env.step(a)
        t = time.perf_counter()
        for _ in range(steps):
            env.step(a)
        step = (time.perf_counter() - t) / steps * 1e3
        t = time.perf_counter()
        for _ in range(10):
            state = u.get_state_dict()
        get = (time.perf_counter() - t) / 10 * 1e3
        t = time.perf_counter()
        for _ in range(10):
            u.set_state_dict(state)
        return step, get, (time.perf_counter() - t) / 10 * 1e3
    finally:
        env.close()


def scripted_ms(seed: int) -> tuple[float, int]:
    """(mean ms per env.step, control steps) over one privileged scripted episode."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from reach_search import run_scripted

    env = make(CEREAL.count)
    try:
        u = env.unwrapped
        spent, n = [0.0], [0]
        inner = u.step

        def timed(action):
            t = time.perf_counter()
            out = inner(action)
            spent[0] += time.perf_counter() - t
            n[0] += 1
            return out

        u.step = env.step = timed
        run_scripted(env, seed)
        return spent[0] / max(n[0], 1) * 1e3, n[0]
    finally:
        env.close()


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--report", type=Path)
    args = ap.parse_args(argv)
    seeds = range(args.seeds)
    runs_rest = {c: [at_rest_ms(c, args.steps, s) for s in seeds] for c in (0, CEREAL.count)}
    rest = {c: statistics.median(r[0] for r in v) for c, v in runs_rest.items()}
    snap = {c: (statistics.median(r[1] for r in v), statistics.median(r[2] for r in v)) for c, v in runs_rest.items()}
    runs = [scripted_ms(s) for s in seeds]
    out = {"env_id": ENV_ID, "pieces": CEREAL.count, "steps": args.steps, "seeds": list(seeds),
           "ms_per_step_at_rest_no_cereal": rest[0], "ms_per_step_at_rest_cereal": rest[CEREAL.count],
           "ms_get_state_dict": {str(c): v[0] for c, v in snap.items()},
           "ms_set_state_dict": {str(c): v[1] for c, v in snap.items()},
           "ms_per_step_scripted_episode": statistics.median(r[0] for r in runs),
           "scripted_episode_steps": [r[1] for r in runs]}
    print(f"{ENV_ID}: env.step at rest {rest[0]:.1f} ms without cereal, {rest[CEREAL.count]:.1f} ms with "
          f"{CEREAL.count} pieces (+{rest[CEREAL.count] - rest[0]:.1f}); over the scripted episode "
          f"{out['ms_per_step_scripted_episode']:.1f} ms per control step ({out['scripted_episode_steps']} steps); "
          f"get_state_dict {snap[0][0]:.1f} / {snap[CEREAL.count][0]:.1f} ms, set_state_dict {snap[0][1]:.1f} / "
          f"{snap[CEREAL.count][1]:.1f} ms (without / with the cereal)")
    if args.report:
        save_atomic(out, args.report)
    return out


if __name__ == "__main__":
    main()
