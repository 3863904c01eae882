"""Benchmarks of issue 5 (Drawer Placing, Kinova Gen3), CPU simulator.

1. ``cem``: with a 3 cm prior noise on held-out seeds, CEM on grasp_handle and grasp_banana:
   step reward and keypoint error at the prior's mean (the reference, measured in the same run)
   and at the refined mean; share of refined keypoints within 1 cm.
2. ``success``: Drawer Placing success over ``--trials`` trials (seeds 10000 on) in the sim world
   (``--packages-dir``: reconstructed packages; default the library) and in proxy-real, against
   the paper's real-robot 80 % and our 90 % goal.
3. ``pipeline``: the wall time of ``roboseek pipeline`` with the packaged actuator, from its
   ``report.json`` (``--pipeline-report``), against the 30-minute goal.

    python bench/drawer_placing.py [--parts cem success pipeline] [--trials 20] [--seeds 3]

Prints a table and writes ``bench_out/drawer_placing.json`` and ``.png``. Medians throughout.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from roboseek_ms.utils.io import save_atomic


def bench_cem(seeds: list[int], noise: float, reacher_kind: str, m: int = 12, k: int = 3, iters: int = 6,
              steps: tuple[str, ...] = ("grasp_handle", "grasp_banana"), workers: int = -1,
              extra: tuple[float, float, int] | None = None) -> dict:
    """``extra``: noisy CEM's (noise_std, noise_decay) and keep_elites (None: roboseek cem's)."""
    from roboseek_ms.cem.optimizer import CEMConfig
    from roboseek_ms.cem.step import CemCmd

    extra = extra or (CemCmd.noise_std, CemCmd.noise_decay, CemCmd.keep_elites)
    from roboseek_ms.cem.pool import EnvSpec, RolloutPool, auto_workers
    from roboseek_ms.cem.step import load_reacher, make_task_env, step_cem

    env_id = "RoboSeek-DrawerPlacing-v1"
    env = make_task_env(env_id, "kinova_gen3", "sim")
    rows = []
    pool = None
    try:
        reacher = load_reacher(env, reacher_kind, "kinova_gen3")
        pool = RolloutPool(EnvSpec(env_id, "kinova_gen3", "sim", None, reacher_kind), auto_workers(workers, m))
        for step in steps:
            for s in seeds:
                cfg = CEMConfig(m=m, n=1, k=k, max_iters=iters, eps=1e-7, noise_std=extra[0], noise_decay=extra[1],
                                keep_elites=extra[2], seed=s)
                rep = step_cem(env, step, noise, s, cfg, reacher, progress=False, pool=pool)
                rep.pop("_result")
                rows.append({k: rep[k] for k in ("step", "seed", "reward_prior", "reward_final", "success_prior",
                                                 "success_final", "keypoint_error_prior_m", "keypoint_error_final_m",
                                                 "reach_gap_prior_m", "reach_gap_final_m",
                                                 "iterations", "rollouts", "wall_time_s")})
                r = rows[-1]
                print(f"  cem {step:13s} seed {s}: reward {r['reward_prior']:.3f} -> {r['reward_final']:.3f}, error "
                      f"{1000 * r['keypoint_error_prior_m']:.1f} -> {1000 * r['keypoint_error_final_m']:.1f} mm, "
                      f"success {r['success_prior']:.0f} -> {r['success_final']:.0f} ({r['wall_time_s']:.0f} s)", flush=True)
    finally:
        if pool is not None:
            pool.close()
        env.close()
    e0 = np.array([r["keypoint_error_prior_m"] for r in rows])
    e1 = np.array([r["keypoint_error_final_m"] for r in rows])
    return {"rows": rows, "prior_noise_m": noise, "reacher": reacher_kind,
            "cem": {"m": m, "k": k, "iters": iters, "noise_std": extra[0], "noise_decay": extra[1],
                    "keep_elites": extra[2]},
            "rollout_workers": auto_workers(workers, m),
            "keypoint_error_prior_median_m": float(np.median(e0)), "keypoint_error_final_median_m": float(np.median(e1)),
            "error_ratio_final_over_prior": float(np.median(e1) / max(np.median(e0), 1e-9)),
            "within_1cm_final": float((e1 < 0.01).mean()), "within_1cm_prior": float((e0 < 0.01).mean()),
            "reward_gain_median": float(np.median([r["reward_final"] - r["reward_prior"] for r in rows])),
            "success_prior": float(np.mean([r["success_prior"] for r in rows])),
            "success_final": float(np.mean([r["success_final"] for r in rows]))}


def bench_success(trials: int, packages_dir: Path | None, reacher_kind: str) -> dict:
    from roboseek_ms.eval.task import EvalCmd, evaluate_task

    out = {}
    for world in ("sim", "proxy-real"):
        t = time.time()
        rep = evaluate_task(EvalCmd(world=world, trials=trials, seed=10_000, reacher=reacher_kind,
                                    packages_dir=packages_dir if world == "sim" else None, progress=False))
        out[world] = {"success_rate": rep["success_rate"], "step_success": rep["step_success"],
                      "ratio_vs_paper_real_80": rep["success_rate"] / 0.8, "wall_time_s": time.time() - t,
                      "failed_seeds": [x["seed"] for x in rep["trials"] if not x["success"]]}
        print(f"  success {world:10s}: {100 * rep['success_rate']:.0f}% over {trials} trials "
              f"({time.time() - t:.0f} s); steps {rep['step_success']}", flush=True)
    return out


def bench_pipeline(report: Path | None) -> dict:
    if report is None or not Path(report).exists():
        return {"skipped": f"no pipeline report at {report}"}
    rep = json.loads(Path(report).read_text())
    wall = float(rep["wall_time_s"])
    return {"wall_time_s": wall, "ratio_vs_goal_30min": wall / 1800.0,
            "stages_s": {k: v.get("seconds") for k, v in rep["stages"].items()},
            "eval": {w: e["success_rate"] for w, e in rep.get("eval", {}).items()}, "config": rep.get("config")}


def plot(res: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [p for p in ("cem", "success") if p in res]
    if not panels:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4), squeeze=False)
    axes = {p: ax for p, ax in zip(panels, axes[0])}
    if "cem" in res:
        rows = res["cem"]["rows"]
        for step, c in (("grasp_handle", "C0"), ("grasp_banana", "C1")):
            r = [x for x in rows if x["step"] == step]
            axes["cem"].scatter([1000 * x["keypoint_error_prior_m"] for x in r], [1000 * x["keypoint_error_final_m"] for x in r],
                            c=c, label=step)
        lim = max([1000 * x["keypoint_error_prior_m"] for x in rows] + [10]) * 1.1
        axes["cem"].plot([0, lim], [0, lim], "k--", lw=0.8)
        axes["cem"].axhline(10, color="gray", lw=0.8, ls=":")
        axes["cem"].set(xlabel="prior keypoint error (mm)", ylabel="after CEM (mm)", title="CEM, 3 cm prior noise")
        axes["cem"].legend()
    if "success" in res:
        worlds = list(res["success"])
        axes["success"].bar(worlds, [100 * res["success"][w]["success_rate"] for w in worlds], color=["C2", "C3"])
        axes["success"].axhline(80, color="k", ls="--", lw=0.8, label="paper, real robot (80%)")
        axes["success"].axhline(90, color="gray", ls=":", lw=0.8, label="goal, proxy-real (90%)")
        axes["success"].set(ylim=(0, 105), ylabel="success (%)", title="Drawer Placing")
        axes["success"].legend(loc="lower right")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)


def cem_extra(a) -> tuple[float, float, int]:
    """The command line's (noise_std, noise_decay, keep_elites), roboseek cem's where not given."""
    from roboseek_ms.cem.step import CemCmd

    given = (a.noise_std, a.noise_decay, a.keep_elites)
    return tuple(d if g is None else g for g, d in zip(given, (CemCmd.noise_std, CemCmd.noise_decay, CemCmd.keep_elites)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", nargs="+", default=["cem", "success", "pipeline"])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=2, help="held-out CEM seeds (from 100)")
    ap.add_argument("--prior-noise", type=float, default=0.03)
    ap.add_argument("--cem-m", type=int, default=12, help="candidates (default: roboseek cem's)")
    ap.add_argument("--cem-k", type=int, default=3)
    ap.add_argument("--cem-iters", type=int, default=6)
    ap.add_argument("--cem-steps", nargs="+", default=["grasp_handle", "grasp_banana"],
                    help="the grasp steps, whose reward measures the keypoint error")
    ap.add_argument("--noise-std", type=float, default=None, help="noisy CEM's extra std (m; default roboseek cem's)")
    ap.add_argument("--noise-decay", type=float, default=None)
    ap.add_argument("--keep-elites", type=int, default=None)
    ap.add_argument("--reacher", default="ik")
    ap.add_argument("--rollout-workers", type=int, default=-1, help="CEM rollout processes beside this one (-1: auto)")
    ap.add_argument("--packages-dir", type=Path, default=None)
    ap.add_argument("--pipeline-report", type=Path, default=Path("runs/pipeline/report.json"))
    ap.add_argument("--out", type=Path, default=Path("bench_out/drawer_placing.json"))
    a = ap.parse_args()
    res: dict = {"machine": {"cpu_count": __import__("os").cpu_count()}}
    if "cem" in a.parts:
        res["cem"] = bench_cem(list(range(100, 100 + a.seeds)), a.prior_noise, a.reacher, a.cem_m, a.cem_k, a.cem_iters,
                               tuple(a.cem_steps), a.rollout_workers, cem_extra(a))
    if "success" in a.parts:
        res["success"] = bench_success(a.trials, a.packages_dir, a.reacher)
    if "pipeline" in a.parts:
        res["pipeline"] = bench_pipeline(a.pipeline_report)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    save_atomic(res, a.out)
    plot(res, a.out.with_suffix(".png"))
    print("\n== Drawer Placing benchmark ==")
    if "cem" in res:
        c = res["cem"]
        print(f"CEM (prior noise {100 * c['prior_noise_m']:.0f} cm, m={c['cem']['m']} k={c['cem']['k']} "
              f"T={c['cem']['iters']}, {len(c['rows'])} runs): keypoint error median "
              f"{1000 * c['keypoint_error_prior_median_m']:.1f} -> {1000 * c['keypoint_error_final_median_m']:.1f} mm "
              f"(ratio {c['error_ratio_final_over_prior']:.2f}); within 1 cm {100 * c['within_1cm_prior']:.0f}% -> "
              f"{100 * c['within_1cm_final']:.0f}%; reward gain median {c['reward_gain_median']:.3f}; step success "
              f"{100 * c['success_prior']:.0f}% -> {100 * c['success_final']:.0f}%")
    for w, s in res.get("success", {}).items():
        print(f"success {w:10s} {100 * s['success_rate']:.0f}% (x{s['ratio_vs_paper_real_80']:.2f} the paper's real 80%)")
    p = res.get("pipeline", {})
    if "wall_time_s" in p:
        print(f"pipeline wall time {p['wall_time_s'] / 60:.1f} min (x{p['ratio_vs_goal_30min']:.2f} the 30-min goal)")
    print(f"wrote {a.out} and {a.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
