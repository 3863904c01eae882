"""Drawer Placing (Gen3) under the boundary: methods x worlds x the robot-side gap, N trials each.

Every cell is ``roboseek eval`` (the same seeds, prior, noise and judge for every method): the
method sees the robot's camera and joints only, keypoints come from the VLM stand-in's pixels on
each trial's image, steps end on what the robot senses. It prints per cell the task success, the
per-step success and the median / 90th-percentile keypoint error per step, and the ratio of each
method's success to the reference measured in the same run (``planner``, the paper's
"Embodied-R1 + motion planner"). Goal (issue 13): roboseek >= 80 % in proxy-real.

    python bench/boundary.py --attention runs/demo/attention.json --packages runs/demo/packages \
        [--trials 20] [--worlds sim proxy-real] [--gap on off] [--report bench_out/boundary.json]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from roboseek_ms.eval.task import EvalCmd, evaluate_task
from roboseek_ms.utils.io import save_atomic


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--attention", default=None, help="roboseek's attention file (roboseek pipeline's)")
    ap.add_argument("--packages", default=None, help="the reconstructed packages (for the sim world)")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=10_000)
    ap.add_argument("--methods", nargs="+", default=["roboseek", "planner"])
    ap.add_argument("--worlds", nargs="+", default=["proxy-real"])
    ap.add_argument("--gap", nargs="+", default=["on"], choices=["on", "off"])
    ap.add_argument("--pixel-noise", type=float, default=4.0)
    ap.add_argument("--wrong-part-prob", type=float, default=0.1)
    ap.add_argument("--report", default=None)
    args = ap.parse_args(argv)
    rows = {}
    for world in args.worlds:
        for gap in (args.gap if world == "proxy-real" else ["off"]):
            for method in args.methods:
                ev = evaluate_task(EvalCmd(
                    method=method, world=world, trials=args.trials, seed=args.seed, progress=False,
                    attention=Path(args.attention) if (args.attention and method == "roboseek") else None,
                    packages_dir=Path(args.packages) if args.packages else None, robot_gap=gap == "on",
                    pixel_noise=args.pixel_noise, wrong_part_prob=args.wrong_part_prob))
                rows[f"{method} / {world} / gap {gap}"] = {k: ev[k] for k in (
                    "success_rate", "step_success", "keypoint_error_m", "trials_run", "wall_time_s", "prior")}
                print(f"done: {method} / {world} / gap {gap}: {100 * ev['success_rate']:.0f}% "
                      f"({ev['wall_time_s']:.0f} s)", flush=True)
    steps = list(next(iter(rows.values()))["step_success"])
    print(f"\n{'method / world / gap':34s} {'trials':>6s} {'success':>8s} {'ratio':>6s}  per step (success %, median/p90 keypoint error mm)")
    for name, r in rows.items():
        ref = rows.get("planner / " + name.split(" / ", 1)[1])
        ratio = f"{r['success_rate'] / ref['success_rate']:6.2f}" if ref and ref["success_rate"] > 0 else f"{'-':>6s}"
        per = "  ".join(f"{s} {100 * r['step_success'][s]:.0f}% ({1000 * r['keypoint_error_m'][s]['median']:.0f}/"
                        f"{1000 * r['keypoint_error_m'][s]['p90']:.0f})" for s in steps if s in r["keypoint_error_m"])
        print(f"{name:34s} {r['trials_run']:6d} {100 * r['success_rate']:7.0f}% {ratio}  {per}")
    print("reference: planner in the same world and gap; goal: roboseek >= 80 % in proxy-real")
    if args.report:
        save_atomic(rows, args.report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
