"""Learning curves at equal steps: the transformer against the MLP, sin/cos against raw angles.

Every variant is trained the same way, from random weights: DAgger from the IK expert in
ManiSkill physics (``roboseek train --backend cpu --finetune-method dagger``, the README's
from-scratch recipe: 8 physx_cpu envs in one worker process, lr 5e-4, seed 11), for the same
number of environment steps, with ``--snapshot-every``. Each snapshot is then judged by
``eval-actuator`` in ManiSkill physics (reach and hold, held-out keypoints, seed 10000). The
figures: success and median position error against environment steps and against training
wall time, the wall time to 90 % and 98 % success, and each variant's final success as a ratio
of the transformer with sin/cos (the reference, trained in the same run).

Writes a PNG and a JSON beside it (written after each variant; ``--resume`` keeps the variants
already in the JSON and reuses finished training runs).

    python bench/actuator_ablation.py [--robot piper] [--steps 49152] [--snapshot-every 8192]
        [--episodes 100] [--variants ...] [--out bench_out/actuator_ablation.png] [--resume]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from roboseek_ms.eval.actuator import EvalActuatorConfig, evaluate_actuator
from roboseek_ms.rl.train import TrainConfig, train
from roboseek_ms.utils.io import save_atomic

REFERENCE = "transformer, sin/cos"
VARIANTS = {  # all with the keypoint also in the TCP frame, as the packaged actuators, but the last
    REFERENCE: dict(arch="transformer", joint_encoding="trig", relative_keypoint=True),
    "transformer, raw angles": dict(arch="transformer", joint_encoding="raw", relative_keypoint=True),
    "MLP, sin/cos": dict(arch="mlp", joint_encoding="trig", relative_keypoint=True),
    "transformer, sin/cos, base-frame keypoint only": dict(arch="transformer", joint_encoding="trig",
                                                           relative_keypoint=False),
}


def slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_")


def train_variant(name: str, robot: str, steps: int, every: int, run_dir: Path, resume: bool) -> Path:
    out = run_dir / slug(name)
    index = out / "snapshots" / "snapshots.json"
    if resume and (out / "train_report.json").exists() and index.exists():
        done = json.loads((out / "train_report.json").read_text())
        if done.get("global_step") == steps:
            return index
    cfg = TrainConfig(robot=robot, backend="cpu", num_envs=8, num_workers=1, finetune_method="dagger",
                      total_steps=steps, num_steps=16, pretrain_updates=8, pretrain_batch=512, lr=5e-4,
                      threads=1, seed=11, snapshot_every=every, out=out, progress=False, **VARIANTS[name])
    train(cfg)
    return index


def judge(robot: str, index: Path, episodes: int) -> list[dict]:
    snaps = json.loads(index.read_text())["snapshots"]
    points = []
    for s in snaps:
        r = evaluate_actuator(EvalActuatorConfig(robot=robot, checkpoint=index.parent / s["path"], episodes=episodes,
                                                 num_envs=8, num_workers=1, progress=False))
        points.append({"env_steps": s["env_steps"], "wall_time_s": s["wall_time_s"],
                       "success_rate": r["success_rate"], "position_error_median_m": r["position_error_median_m"]})
        print(f"  {s['env_steps']:7d} steps {s['wall_time_s']:6.0f} s: success {100 * r['success_rate']:5.1f} %, "
              f"median {1000 * r['position_error_median_m']:5.1f} mm", flush=True)
    return points


def time_to(points: list[dict], rate: float) -> float | None:
    hit = [p["wall_time_s"] for p in points if p["success_rate"] >= rate]
    return hit[0] if hit else None


def plot(curves: dict, robot: str, episodes: int, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for name, pts in curves.items():
        steps = [p["env_steps"] for p in pts]
        axes[0].plot(steps, [100 * p["success_rate"] for p in pts], marker="o", label=name)
        axes[1].plot([p["wall_time_s"] / 60 for p in pts], [100 * p["success_rate"] for p in pts], marker="o",
                     label=name)
        axes[2].semilogy(steps, [1000 * p["position_error_median_m"] for p in pts], marker="o", label=name)
    axes[0].set_xlabel("environment steps (ManiSkill physics, DAgger from the IK expert)")
    axes[1].set_xlabel("training wall time (min, this machine)")
    axes[2].set_xlabel("environment steps")
    for ax in axes[:2]:
        ax.set_ylabel(f"held-out success, % ({episodes} episodes, reach and hold)")
        ax.set_ylim(0, 100)
        ax.axhline(98, color="grey", ls=":", lw=1)
    axes[2].set_ylabel("median position error (mm)")
    axes[2].axhline(3, color="grey", ls=":", lw=1)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Actuator ablations from random weights, {robot}")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="piper")
    ap.add_argument("--steps", type=int, default=49_152)
    ap.add_argument("--snapshot-every", type=int, default=8_192)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--out", default="bench_out/actuator_ablation.png")
    ap.add_argument("--runs", default="bench_out/actuator_ablation_runs")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--resume", action="store_true")
    args = ap.parse_args(argv)
    if args.snapshot_every <= 0 or args.steps < args.snapshot_every:
        raise SystemExit(f"--snapshot-every must be in (0, --steps], got {args.snapshot_every} with {args.steps}")
    out = Path(args.out)
    store = out.with_suffix(".json")
    curves: dict = {}
    if args.resume and store.exists():
        kept = json.loads(store.read_text())
        if kept.get("robot") == args.robot and kept.get("steps") == args.steps and kept.get("episodes") == args.episodes:
            curves = {k: v for k, v in kept["curves"].items() if k in args.variants}
    for name in args.variants:
        if name in curves:
            print(f"{name}: kept from {store}")
            continue
        print(f"{name}: training {args.steps} steps", flush=True)
        index = train_variant(name, args.robot, args.steps, args.snapshot_every, Path(args.runs), args.resume)
        curves[name] = judge(args.robot, index, args.episodes)
        save_atomic({"robot": args.robot, "steps": args.steps, "episodes": args.episodes, "curves": curves}, store)
        plot(curves, args.robot, args.episodes, out)
    print(f"wrote {out} and {store}")
    ref = curves.get(REFERENCE)
    print(f"{'variant':48s} {'success':>8s} {'median mm':>9s} {'to 90 %':>8s} {'to 98 %':>8s} {'ratio':>6s}")
    for name, pts in curves.items():
        last = pts[-1]
        t90, t98 = (time_to(pts, r) for r in (0.9, 0.98))
        fmt = lambda t: f"{t / 60:6.1f} m" if t is not None else f"{'-':>8s}"  # noqa: E731
        ratio = f"{last['success_rate'] / max(ref[-1]['success_rate'], 1e-9):6.2f}" if ref else f"{'-':>6s}"
        print(f"{name:48s} {100 * last['success_rate']:7.1f}% {1000 * last['position_error_median_m']:9.1f} "
              f"{fmt(t90)} {fmt(t98)} {ratio}")
    print(f"(after {args.steps} steps each; ratio: final success over the {REFERENCE!r} reference's)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
