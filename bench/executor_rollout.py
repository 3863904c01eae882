"""What one CEM rollout of a Drawer Placing step costs on the CPU simulator (IK reacher).

For each step, the state before it is reached once (seed 0, the env's own keypoints), then the
step is rolled out ``--repeats`` times from that snapshot, as ``roboseek cem`` does. Printed per
step: the median seconds per rollout, its control steps, milliseconds per control step, and the
reference measured in the same run: a bare control step of the same env from the same state
(a zero arm action; physics, the task's evaluation and the observation, no reacher). The ratio
is the executor's cost per control step over the bare step's.

    python bench/executor_rollout.py [--repeats 5] [--steps grasp_handle ...] [--robot kinova_gen3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

STEPS = ["grasp_handle", "open_drawer", "grasp_banana", "place_banana", "close_drawer"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", nargs="+", default=STEPS, choices=STEPS)
    ap.add_argument("--robot", default="kinova_gen3")
    args = ap.parse_args(argv)
    from roboseek_ms.cem.step import EnvSnapshot, load_reacher, make_task_env, run_to_step
    from roboseek_ms.execute.executor import run_step
    from roboseek_ms.tasks.steps import step_keypoint_pose

    env = make_task_env("RoboSeek-DrawerPlacing-v1", args.robot)
    u = env.unwrapped
    reacher = load_reacher(env, "ik", args.robot)
    rows = []
    try:
        for name in args.steps:
            run_to_step(env, name, 0, reacher)
            step = u.step_by_name(name)
            i = u.step_names.index(name)
            previous = u.task_steps[i - 1] if i else None
            snap = EnvSnapshot(env)
            pos, quat = (t.cpu().float() for t in step_keypoint_pose(u, step))
            times, ctrl = [], 0
            for _ in range(args.repeats):
                snap.restore(env)
                e0 = int(u.elapsed_steps.max())
                t = time.perf_counter()
                run_step(env, step, pos, quat, reacher, previous)
                times.append(time.perf_counter() - t)
                ctrl = int(u.elapsed_steps.max()) - e0
            snap.restore(env)
            zero = torch.zeros(env.action_space.shape)
            bare = []
            for _ in range(max(20, ctrl)):
                t = time.perf_counter()
                env.step(zero)
                bare.append(time.perf_counter() - t)
            med = statistics.median(times)
            per = 1000 * med / max(ctrl, 1)
            ref = 1000 * statistics.median(bare)
            rows.append((name, med, ctrl, per, ref))
            print(f"{name:13s} {med:6.2f} s/rollout  {ctrl:4d} control steps  {per:6.1f} ms/step  "
                  f"bare step {ref:5.1f} ms  ratio {per / ref:5.2f}", flush=True)
    finally:
        env.close()
    total = sum(r[1] for r in rows)
    print(f"one rollout of each step: {total:.2f} s (median of {args.repeats}); ratio: the executor's ms per control "
          "step over a bare control step's, same env and state")
    return 0


if __name__ == "__main__":
    sys.exit(main())
