"""Quality of the packaged actuators in ManiSkill physics: ``eval-actuator`` on 500 held-out
keypoints per robot. Goal: success >= 98 % at 1 cm / 0.1 rad, median position error <= 3 mm.

Episodes run their full 100 steps (reach and hold) and are judged at the last. The reference,
measured in the same run on the same keypoints: the IK expert the actuators imitate (its ratio
is the actuator's figure over the expert's).

    python bench/actuator_quality.py [--episodes 500] [--robots kinova_gen3 piper] [--report R.json]
"""

from __future__ import annotations

import argparse
import sys

from roboseek_ms.utils.io import save_atomic
from roboseek_ms.eval.actuator import EvalActuatorConfig, evaluate_actuator


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--robots", nargs="+", default=["kinova_gen3", "piper"])
    ap.add_argument("--num-envs", type=int, default=4)
    ap.add_argument("--checkpoint", default=None, help="judge this checkpoint instead of the packaged one")
    ap.add_argument("--report", default=None)
    ap.add_argument("--no-reference", action="store_true", help="skip the IK expert")
    args = ap.parse_args(argv)
    keys = ("success_rate", "reached_rate", "position_error_median_m", "position_error_p90_m",
            "orientation_error_median_rad", "episodes", "seed", "wall_time_s", "checkpoint")
    rows = {}
    for robot in args.robots:
        for who in ("actuator",) + (() if args.no_reference else ("IK expert",)):
            r = evaluate_actuator(EvalActuatorConfig(robot=robot, episodes=args.episodes, num_envs=args.num_envs,
                                                     checkpoint=args.checkpoint, progress=False,
                                                     expert=who == "IK expert"))
            rows[f"{robot} / {who}"] = {k: r[k] for k in keys}
    print(f"{'robot / who':24s} {'episodes':>8s} {'success':>8s} {'reached':>8s} {'pos med mm':>10s} "
          f"{'pos p90 mm':>10s} {'rot med rad':>11s} {'success ratio':>13s}")
    for name, r in rows.items():
        ref = rows.get(name.split(" / ")[0] + " / IK expert")
        ratio = f"{r['success_rate'] / max(ref['success_rate'], 1e-9):13.3f}" if ref else f"{'-':>13s}"
        print(f"{name:24s} {r['episodes']:8d} {100 * r['success_rate']:7.1f}% {100 * r['reached_rate']:7.1f}% "
              f"{1000 * r['position_error_median_m']:10.1f} {1000 * r['position_error_p90_m']:10.1f} "
              f"{r['orientation_error_median_rad']:11.3f} {ratio}")
    print("goal: success >= 98 %, median position error <= 3 mm (judged at the last of 100 steps)")
    if args.report:
        save_atomic(rows, args.report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
