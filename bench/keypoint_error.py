"""Keypoint error of the perceived steps in proxy-real: the prior alone, the prior with the
reconstructed package registered into the trial's point cloud, and that plus CEM's residual.

Each trial resets proxy-real with its seed (placements, the robot gap's camera and depth errors)
and perceives Drawer Placing's two perceived keypoints from the initial scene (the banana's does
not move before its step), through the robot's view only, the same way ``roboseek`` does at trial
time; the error is the distance to the ground-truth keypoint. Ratios are against the prior alone,
measured in the same run.

    python bench/keypoint_error.py --attention runs/demo/attention.json [--trials 30] [--seed 20000]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from roboseek_ms.eval.methods import RoboSeekMethod
from roboseek_ms.execute.episode import KeypointSource
from roboseek_ms.execute.robot import robot_view, true_camera
from roboseek_ms.perception.pointing import OraclePointer
from roboseek_ms.tasks.registry import make_task_env
from roboseek_ms.tasks.steps import step_keypoint_pose
from roboseek_ms.utils.io import save_atomic

ENV = "RoboSeek-DrawerPlacing-v1"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--attention", required=True)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--seed", type=int, default=20_000)
    ap.add_argument("--pixel-noise", type=float, default=4.0)
    ap.add_argument("--wrong-part-prob", type=float, default=0.1)
    ap.add_argument("--report", default=None)
    args = ap.parse_args(argv)
    env = make_task_env(ENV, "kinova_gen3", "proxy-real")
    u = env.unwrapped
    method = RoboSeekMethod(attention=Path(args.attention))
    method.prepare(ENV, "kinova_gen3", u.step_names)
    steps = [s for s in u.task_steps if s.perceived]
    errs = {s.name: {"prior alone": [], "+ registration": [], "+ registration + residual": []} for s in steps}
    for i in range(args.trials):
        seed = args.seed + i
        env.reset(seed=seed)
        robot = robot_view(env, seed)
        for s in steps:
            truth = step_keypoint_pose(u, s)[0][0].numpy()
            for label, models, residuals in (("prior alone", {}, {}), ("+ registration", method.models, {}),
                                             ("+ registration + residual", method.models, method.residuals)):
                pointer = OraclePointer(lambda st, e: step_keypoint_pose(u, st)[0][e].cpu().numpy(),
                                        lambda: true_camera(env), args.pixel_noise, args.wrong_part_prob, seed=seed)
                src = KeypointSource(pointer, residuals, models=models, aliases=method.aliases)
                p, _ = src(robot, s, {})
                errs[s.name][label].append(float(np.linalg.norm(p[0].numpy() - truth)))
    env.close()
    rows = {}
    print(f"{'step':14s} {'keypoint from':28s} {'median mm':>9s} {'p90 mm':>7s} {'ratio':>6s}   ({args.trials} trials from seed {args.seed})")
    for name, by in errs.items():
        ref = float(np.median(by["prior alone"]))
        for label, v in by.items():
            med, p90 = float(np.median(v)), float(np.percentile(v, 90))
            rows[f"{name} / {label}"] = {"median_m": med, "p90_m": p90, "trials": len(v)}
            print(f"{name:14s} {label:28s} {1000 * med:9.1f} {1000 * p90:7.1f} {med / ref:6.2f}")
    print("reference: the prior alone (the VLM stand-in's pixel lifted with the robot's depth)")
    if args.report:
        save_atomic(rows, args.report)
    return 0


if __name__ == "__main__":
    torch.set_num_threads(1)
    sys.exit(main())
