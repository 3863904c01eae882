"""Simulation and rendering throughput of RoboSeek-Reach-v1 on one CPU env.

Prints steps per second of Reach-v1 with each robot (random actions, ``pd_joint_delta_pos``,
state observations) next to ManiSkill's own PushCube-v1 with its Panda measured in the same run,
as a ratio (goal >= 0.8), and seconds per rendered 512x512 frame (first frame apart).
Medians over repeats; these machines are shared and noisy.

    python bench/sim_throughput.py [--steps 1000] [--repeats 5] [--report bench.json]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import gymnasium as gym
import numpy as np

import mani_skill.envs  # noqa: F401
import roboseek_ms  # noqa: F401
from roboseek_ms.utils.io import save_atomic


def steps_per_second(env_id: str, robot: str, steps: int, repeats: int) -> list[float]:
    env = gym.make(env_id, robot_uids=robot, obs_mode="state", control_mode="pd_joint_delta_pos",
                   sim_backend="physx_cpu", render_mode=None)
    rng = np.random.default_rng(0)
    try:
        env.reset(seed=0)
        actions = rng.uniform(-1, 1, (steps,) + env.action_space.shape).astype(np.float32)
        for a in actions[:50]:  # warm-up
            env.step(a)
        rates = []
        for _ in range(repeats):
            env.reset(seed=0)
            t = time.perf_counter()
            for a in actions:
                _, _, term, trunc, _ = env.step(a)
                if bool(term.any()) or bool(trunc.any()):
                    env.reset()
            rates.append(steps / (time.perf_counter() - t))
        return rates
    finally:
        env.close()


def render_seconds(robot: str, frames: int) -> tuple[float, list[float]]:
    env = gym.make("RoboSeek-Reach-v1", robot_uids=robot, obs_mode="state", render_mode="rgb_array")
    try:
        env.reset(seed=0)
        t = time.perf_counter()
        img = env.render()
        first = time.perf_counter() - t
        assert tuple(img.shape[-3:]) == (512, 512, 3), img.shape
        times = []
        for _ in range(frames):
            env.step(env.action_space.sample())
            t = time.perf_counter()
            env.render()
            times.append(time.perf_counter() - t)
        return first, times
    finally:
        env.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--report", default=None)
    args = ap.parse_args(argv)

    results: dict = {"config": vars(args), "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                                                       "python": sys.version.split()[0]}}
    ref = steps_per_second("PushCube-v1", "panda", args.steps, args.repeats)
    ref_med = statistics.median(ref)
    results["reference"] = {"env": "PushCube-v1", "robot": "panda", "steps_per_s_median": ref_med, "runs": ref}
    print(f"{'env':24s} {'robot':12s} {'steps/s (median)':>17s} {'ratio':>7s}")
    print(f"{'PushCube-v1':24s} {'panda':12s} {ref_med:17.0f} {1.0:7.2f}")
    results["reach"] = {}
    for robot in ("kinova_gen3", "piper"):
        r = steps_per_second("RoboSeek-Reach-v1", robot, args.steps, args.repeats)
        med = statistics.median(r)
        results["reach"][robot] = {"steps_per_s_median": med, "runs": r, "ratio_vs_pushcube": med / ref_med}
        print(f"{'RoboSeek-Reach-v1':24s} {robot:12s} {med:17.0f} {med / ref_med:7.2f}")
    print(f"\n{'render 512x512':24s} {'robot':12s} {'first frame s':>14s} {'s/frame (median)':>17s}")
    results["render"] = {}
    for robot in ("kinova_gen3", "piper"):
        first, times = render_seconds(robot, args.frames)
        med = statistics.median(times)
        results["render"][robot] = {"first_frame_s": first, "s_per_frame_median": med}
        print(f"{'RoboSeek-Reach-v1':24s} {robot:12s} {first:14.2f} {med:17.3f}")
    goal = min(v["ratio_vs_pushcube"] for v in results["reach"].values())
    print(f"\nworst Reach/PushCube ratio {goal:.2f} (goal >= 0.8)")
    if args.report:
        save_atomic(results, args.report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
