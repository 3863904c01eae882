"""Registration error of roboseek's package registration, with the model's visible surface
(the sixteenth session's registration) against the whole surface (the one before it).

Each trial resets a task's env with its seed and registers the task's own ground-truth package
(the library's, with the task's class keypoint rules: so the model's geometry is exact and what
is measured is the registration alone, not the reconstruction) into the robot's view of the
initial scene, seeded where a prior would be: the ground-truth keypoint moved by N(0, ``--seed-noise``)
per axis. The arm is left out of the depth as roboseek does. The error is the distance from the
registered keypoint to the ground-truth keypoint. Only the steps whose keypoint the camera sees
at reset are measured (a grasp of an object still in a closed drawer or oven is not).

Variants, all on the same views and seeds:
- ``whole surface``: the view's points paired with the model's whole surface, plain least
  squares (the registration before the sixteenth session) -- the reference of the ratios;
- ``whole surface + robust``: the same with Cauchy weights and the best iteration kept;
- ``visible surface + robust``: what roboseek uses now.

    python bench/registration_error.py [--trials 6] [--seed 20000] [--world library|proxy-real] [--tasks Drawer,Oven]
    python bench/registration_error.py --world sim --packages runs/dpo/packages --tasks DrawerPickOut

The world ``library`` renders the depth exactly and places the camera where the method believes it
is; ``proxy-real`` adds the robot's gap (depth noise, the camera's extrinsic error), which moves
every variant's error by about the same amount. ``sim`` builds the scene from a pipeline run's
reconstructed packages and registers those same packages (CEM's setting).
"""

from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path

import numpy as np
import torch

from roboseek_ms.execute.episode import KeypointSource, arm_spheres
from roboseek_ms.execute.robot import robot_view
from roboseek_ms.perception.geometry import view_points
from roboseek_ms.perception.registration import PackageModel, register
from roboseek_ms.tasks.registry import make_task_env
from roboseek_ms.tasks.steps import step_keypoint_pose
from roboseek_ms.utils.io import save_atomic

# (env id, robot, the steps whose keypoint the camera sees at reset)
TASKS = {
    "DrawerPlacing": ("RoboSeek-DrawerPlacing-v1", "kinova_gen3", ("grasp_handle",)),
    "DrawerPickOut": ("RoboSeek-DrawerPickOut-v1", "piper", ("grasp_handle",)),
    "OvenPlacing": ("RoboSeek-OvenPlacing-v1", "kinova_gen3", ("grasp_handle",)),
    "MicrowavePlacing": ("RoboSeek-MicrowavePlacing-v1", "piper", ("grasp_handle",)),
    "Barbecue": ("RoboSeek-Barbecue-v1", "kinova_gen3", ("grasp_brush",)),
    "PourMilk": ("RoboSeek-PourMilk-v1", "kinova_gen3", ("grasp_cup",)),
    "PourFood": ("RoboSeek-PourFood-v1", "kinova_gen3", ("grasp_lid",)),
}
VARIANTS = {"whole surface": dict(visibility=False, robust=None),
            "whole surface + robust": dict(visibility=False, robust=0.3),
            "visible surface + robust": dict(visibility=True, robust=0.3)}
REFERENCE = "whole surface"
ARM_RADIUS = 0.06  # KeypointSource.self_filter's default


def measure(task: str, trials: int, seed0: int, world: str, seed_noise: float, rng, packages=None) -> dict:
    env_id, robot, step_names = TASKS[task]
    env = make_task_env(env_id, robot, world, packages_dir=packages)
    u = env.unwrapped
    cls = type(u)
    models = {}
    errs = {s: {v: [] for v in VARIANTS} for s in step_names}
    used = {s: {v: [] for v in VARIANTS} for s in step_names}
    gate = KeypointSource(None)
    try:
        for obj in {s.object for s in u.task_steps if s.name in step_names}:
            models[obj] = PackageModel.from_package(u.packages[obj]["root"], derived=partial(cls.package_keypoints, obj))
        for i in range(trials):
            seed = seed0 + i
            env.reset(seed=seed)
            robot_v = robot_view(env, seed)
            view = robot_v.camera()[0]
            pts = view_points(view)
            arm = arm_spheres(robot_v.link_positions(), ARM_RADIUS)[0]
            for name in step_names:
                step = next(s for s in u.task_steps if s.name == name)
                truth = step_keypoint_pose(u, step)[0][0].double().cpu().numpy()
                start = truth + rng.normal(0.0, seed_noise, 3)
                model = models[step.object]
                names = cls.KEYPOINT_ALIASES.get(step.object, {}).get(step.keypoint, (step.keypoint,))
                for label, kw in VARIANTS.items():
                    reg = register(model, view, start, names, exclude=arm, **kw)
                    k = reg.pose[:3, :3] @ model.keypoint(names) + reg.pose[:3, 3]
                    errs[name][label].append(float(np.linalg.norm(k - truth)))
                    # roboseek's checks: a registration that does not pass leaves the prior's point
                    gap = float(np.linalg.norm(pts - k, axis=-1).min())
                    used[name][label].append(gate.accepts(reg, gap))
    finally:
        env.close()
    return errs, used


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=6)
    ap.add_argument("--seed", type=int, default=20_000)
    ap.add_argument("--world", choices=("library", "proxy-real", "sim"), default="library")
    ap.add_argument("--packages", type=Path, default=None,
                    help="world sim: the reconstructed packages (a pipeline run's packages/), one task at a time")
    ap.add_argument("--seed-noise", type=float, default=0.01, help="std (m) per axis of the registration's seed point")
    ap.add_argument("--tasks", default=",".join(TASKS), help=f"comma-separated, of {list(TASKS)}")
    ap.add_argument("--report", default=None)
    args = ap.parse_args(argv)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        ap.error(f"--tasks: unknown {unknown}; valid: {list(TASKS)}")
    if (args.world == "sim") != (args.packages is not None):
        ap.error("--packages goes with --world sim, and the sim world needs it")
    if args.packages is not None and len(tasks) != 1:
        ap.error(f"--packages: one task's packages, and --tasks names {tasks}")
    rng = np.random.default_rng(args.seed)
    rows = {}
    print(f"{'task / step':32s} {'variant':26s} {'median mm':>9s} {'max mm':>7s} {'ratio':>6s} {'passed':>6s}"
          f"   ({args.trials} trials from seed {args.seed}, world {args.world}, seed noise {1000 * args.seed_noise:.0f} mm)")
    for task in tasks:
        errs, used = measure(task, args.trials, args.seed, args.world, args.seed_noise, rng, args.packages)
        for step, by in errs.items():
            ref = float(np.median(by[REFERENCE]))
            for label, v in by.items():
                med, mx, n_used = float(np.median(v)), float(np.max(v)), int(sum(used[step][label]))
                rows[f"{task} / {step} / {label}"] = {"median_m": med, "max_m": mx, "trials": len(v), "passed": n_used,
                                                      "ratio_to_reference": med / ref if ref > 0 else None}
                print(f"{task + ' / ' + step:32s} {label:26s} {1000 * med:9.1f} {1000 * mx:7.1f} {med / ref:6.2f}"
                      f" {n_used:>4d}/{len(v)}", flush=True)
    print(f"ratio: the variant's median error over the {REFERENCE!r} registration's on the same views and seeds;"
          " passed: the registrations that pass roboseek's checks (fitness, the keypoint's gap to the depth points),"
          " where a trial reads the registered keypoint (else the prior's point)")
    if args.report:
        save_atomic(rows, args.report)
    return 0


if __name__ == "__main__":
    torch.set_num_threads(1)
    sys.exit(main())
