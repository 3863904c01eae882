"""Quality of the packaged actuators in ManiSkill physics: ``eval-actuator`` on 500 held-out
keypoints per robot. Goal: success >= 98 % at 1 cm / 0.1 rad, median position error <= 3 mm.

Also prints, from each checkpoint's training history, the wall-clock to 90 % and 98 % success
(learner-driven episodes on the twin during pre-training).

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
    args = ap.parse_args(argv)
    rows = {}
    for robot in args.robots:
        r = evaluate_actuator(EvalActuatorConfig(robot=robot, episodes=args.episodes, num_envs=args.num_envs,
                                                 checkpoint=args.checkpoint, progress=False))
        rows[robot] = {k: r[k] for k in ("success_rate", "position_error_median_m", "position_error_p90_m",
                                         "orientation_error_median_rad", "episodes", "seed", "wall_time_s",
                                         "checkpoint")}
    print(f"{'robot':12s} {'episodes':>8s} {'success':>8s} {'pos med mm':>10s} {'pos p90 mm':>10s} {'rot med rad':>11s}")
    for robot, r in rows.items():
        print(f"{robot:12s} {r['episodes']:8d} {100 * r['success_rate']:7.1f}% {1000 * r['position_error_median_m']:10.1f} "
              f"{1000 * r['position_error_p90_m']:10.1f} {r['orientation_error_median_rad']:11.3f}")
    print("goal: success >= 98 %, median position error <= 3 mm")
    if args.report:
        save_atomic(rows, args.report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
