"""``roboseek pipeline``: the whole RoboSeek loop for a task, from captures to proxy-real videos.

For ``--task DrawerPlacing --robot kinova_gen3``, into ``--out`` (stages write their own folders
atomically; ``report.json`` at the end):

1. **capture**: RGB-D captures of the library's banana, and of the drawer cabinet closed and
   opened by 15 cm (the interaction that reveals the joint), CPU renderer, RealSense-style noise;
2. **reconstruct**: the banana by TSDF fusion, carving and CoACD; the cabinet as a two-link
   articulated package from the two states;
3. **prior**: per step, the noisy oracle proposes the keypoint (``--prior-noise`` m per axis) in
   the sim world built from the reconstructed packages;
4. **fine-tune** (unless ``--no-finetune``): the actuator, around each step's prior;
5. **CEM** per step (in order; each step starts where the refined earlier steps leave the scene),
   its history as JSON and PNG; the residuals (refined mean minus the keypoint, in the keypoint's
   frame) go into ``attention.json``, where the refined mean's reward is at least the prior's;
6. **evaluate** in the sim world (reconstructed packages) and the proxy-real world (ground-truth
   library, its own physics, noise and control delay), ``--trials`` each, with a video of the
   first trial of each world.
"""

from __future__ import annotations

import contextlib
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from roboseek_ms.cem.step import CemCmd
from roboseek_ms.utils.io import save_atomic

TASKS = {"DrawerPlacing": ("RoboSeek-DrawerPlacing-v1", ("kinova_gen3",))}


@dataclass(frozen=True)
class PipelineCmd:
    """Capture -> reconstruction -> prior -> actuator fine-tuning -> CEM per step -> evaluation in
    both worlds with videos, and a short report."""

    task: str = "DrawerPlacing"
    robot: str = "kinova_gen3"
    out: Path = Path("runs/pipeline")
    seed: int = 0
    """Capture, prior and CEM scene seed; evaluation trials use --eval-seed onwards."""
    views: int = 24
    """Views per capture."""
    capture_size: tuple[int, int] = (640, 480)
    prior_noise: float = 0.03
    cem_steps: tuple[str, ...] = ()
    """Steps to refine with CEM (default: all)."""
    cem_m: int = 12
    cem_k: int = 3
    cem_iters: int = 6
    """72 rollouts a step, ``roboseek cem``'s budget: with the noise and kept elite below it
    brought grasp_handle and grasp_banana within 1 cm on 4 of 4 held-out seeds each in physics
    (``bench/drawer_placing.py``); on a model of a grasp step's reward (``bench/cem_budget.py``,
    3 cm prior) 95 % of runs end within 1 cm. A rollout costs 0.1-2.2 s here
    (``bench/executor_rollout.py``)."""
    cem_noise_std: float = CemCmd.noise_std
    """Noisy CEM's extra std (m) and its decay per iteration (``roboseek cem``'s defaults)."""
    cem_noise_decay: float = CemCmd.noise_decay
    cem_keep_elites: int = CemCmd.keep_elites
    """Elites carried, with their returns, into the next iteration's selection."""
    residual_min_gain: float = 0.01
    """A step keeps CEM's refinement (a residual on perception's keypoint) only where CEM's mean
    beats the keypoint itself by this much on CEM's return (see ``keep_refined``)."""
    no_finetune: bool = False
    """Use the packaged actuator as it is."""
    finetune_steps: int = 8192
    reacher: str = "ik"
    """ik (the default), auto or actuator: see ``roboseek eval --help``. Fine-tuning runs only
    for auto and actuator."""
    rollout_workers: int = -1
    """Processes that share CEM's rollouts with this one (``roboseek cem --help``); -1: auto."""
    trials: int = 10
    eval_seed: int = 10_000
    video: bool = True
    reuse: bool = True
    """Keep the captures and packages of an earlier run in --out (they depend on --seed and
    --views only)."""
    progress: bool = True

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"--task: unknown task {self.task!r}; valid: {sorted(TASKS)}")
        env_id, robots = TASKS[self.task]
        if self.robot not in robots:
            raise ValueError(f"--robot: {self.task} runs on {list(robots)}, got {self.robot!r}")
        if self.trials < 1 or self.views < 3:
            raise ValueError(f"--trials must be >= 1 and --views >= 3, got {self.trials}, {self.views}")


def _stage(report: dict, name: str, t0: float, **fields) -> None:
    report["stages"][name] = {"seconds": round(time.time() - t0, 1), **fields}
    print(f"[pipeline] {name}: {time.time() - t0:.0f} s " + " ".join(f"{k}={v}" for k, v in fields.items()
                                                                     if isinstance(v, (int, float, str))), flush=True)


def capture_and_reconstruct(cfg: PipelineCmd, report: dict) -> Path:
    """Stages 1-2; returns the packages folder (``drawer_cabinet/``, ``banana/``)."""
    from roboseek_ms.reconstruct.articulation import (ArticulationConfig, build_articulated_package,
                                                      ground_truth_joint)
    from roboseek_ms.reconstruct.build import reconstruct_capture
    from roboseek_ms.reconstruct.capture import CaptureConfig, library_scene, render_capture
    from roboseek_ms.reconstruct.metrics import joint_errors

    out = Path(cfg.out)
    pk = out / "packages"
    if cfg.reuse and (pk / "banana" / "asset.json").exists() and (pk / "drawer_cabinet" / "asset.json").exists():
        report["stages"]["capture"] = report["stages"]["reconstruct"] = {"reused": str(pk)}
        print(f"[pipeline] capture, reconstruct: reusing {pk}")
        return pk
    t0 = time.time()
    w, h = cfg.capture_size
    ccfg = CaptureConfig(views=cfg.views, width=w, height=h, seed=cfg.seed)
    caps = out / "captures"
    for sub in ("banana", "cabinet_closed", "cabinet_open"):
        if (caps / sub).exists():
            shutil.rmtree(caps / sub)
    lib = out / "library"
    render_capture(library_scene(["banana"], seed=cfg.seed, library_dir=lib), caps / "banana", ccfg, cfg.progress)
    render_capture(library_scene(["drawer_cabinet"], seed=cfg.seed, library_dir=lib), caps / "cabinet_closed", ccfg,
                   cfg.progress)
    render_capture(library_scene(["drawer_cabinet"], seed=cfg.seed, library_dir=lib,
                                 qpos={"drawer_cabinet": {"drawer_joint": 0.15}}), caps / "cabinet_open", ccfg, cfg.progress)
    _stage(report, "capture", t0, views=cfg.views, size=f"{w}x{h}", folder=str(caps))
    t0 = time.time()
    tmp = out / ".packages-tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    rec = reconstruct_capture(caps / "banana", tmp, names=["banana"], progress=cfg.progress)
    art = build_articulated_package(caps / "cabinet_closed", caps / "cabinet_open", tmp / "drawer_cabinet",
                                    "drawer_cabinet", ArticulationConfig(template="drawer"), progress=cfg.progress)
    truth = ground_truth_joint(caps / "cabinet_open")
    errors = joint_errors(art["estimate_world"], truth) if truth else {}
    if pk.exists():
        shutil.rmtree(pk)
    tmp.rename(pk)
    m = rec["objects"][0]["metrics"]
    _stage(report, "reconstruct", t0, banana_visible_chamfer_mm=m.get("visible_chamfer_l1_mm"),
           banana_hulls=m.get("hulls"), drawer_joint=art["joint"]["type"],
           drawer_axis_error_deg=errors.get("axis_error_deg"), drawer_origin_error_mm=errors.get("origin_error_mm"),
           packages=str(pk))
    return pk


def keep_refined(rep: dict, min_gain: float = 0.01) -> bool:
    """Whether a step keeps CEM's refinement, as a residual on perception's keypoint: where CEM's
    mean beats the keypoint itself (residual 0, what execution does without one) by ``min_gain``
    on the return CEM maximised (the step's reward less the weighted reach gap), in the scene
    CEM ran in. Otherwise the step keeps perception's keypoint.

    Why against the keypoint and not the prior: the residual is applied to perception's keypoint
    in every later scene, so what it carries is CEM's offset from that keypoint. Where the reward
    is flat around it (a release over a tray, a push that shuts the drawer either way) the offset
    is wherever CEM stopped, and it does not carry over: in the demo, place_banana's residual
    (74 mm, beating its noisy prior by 0.06) and close_drawer's (45 mm) cost 2 of 10 sim trials;
    without them 10 of 10."""
    return rep["return_final"] >= rep["return_keypoint"] + min_gain


def run_pipeline(cfg: PipelineCmd) -> dict:
    from roboseek_ms.cem.optimizer import CEMConfig, plot_history, save_history
    from roboseek_ms.cem.pool import EnvSpec, RolloutPool, auto_workers
    from roboseek_ms.cem.step import load_reacher, make_task_env, step_cem
    from roboseek_ms.eval.task import EvalCmd, evaluate_task

    t_all = time.time()
    env_id = TASKS[cfg.task][0]
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    report: dict = {"command": "pipeline", "task": cfg.task, "env": env_id, "robot": cfg.robot,
                    "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}, "stages": {}}
    pk = capture_and_reconstruct(cfg, report)

    # 3-5: prior, fine-tuning and CEM per step, in the sim world of the reconstructed packages
    env = make_task_env(env_id, cfg.robot, "sim", pk)
    stack = contextlib.ExitStack()
    residuals: dict[str, list[float]] = {}
    cem_reports = {}
    try:
        u = env.unwrapped
        steps = list(cfg.cem_steps) or u.step_names
        for s in steps:
            u.step_by_name(s)  # unknown names fail before any work
        ccfg = CEMConfig(m=cfg.cem_m, n=1, k=cfg.cem_k, max_iters=cfg.cem_iters, eps=1e-6, noise_std=cfg.cem_noise_std,
                         noise_decay=cfg.cem_noise_decay, keep_elites=cfg.cem_keep_elites,
                         seed=cfg.seed)
        t0 = time.time()
        finetuned = []
        ckpt = None
        if not cfg.no_finetune and cfg.reacher != "ik":
            from roboseek_ms.execute.executor import IKReacher
            from roboseek_ms.rl.finetune import finetune_around_step

            for s in steps:
                ft = finetune_around_step(env, s, cfg.robot, cfg.prior_noise, cfg.seed, cfg.finetune_steps,
                                          checkpoint=ckpt, progress=cfg.progress, reacher=IKReacher(env))
                ckpt = ft["checkpoint"]
                finetuned.append(ft["space"])
                print(f"[pipeline] fine-tuned around {s}: twin success {ft['twin_success_before']:.2f} -> "
                      f"{ft['twin_success_after']:.2f} ({ft['wall_time_s']:.0f} s)", flush=True)
            dest = out / "actuator_finetuned.pt"
            shutil.copyfile(ckpt, dest)
            ckpt = dest
        _stage(report, "finetune", t0, skipped=str(cfg.no_finetune or cfg.reacher == "ik"),
               checkpoint=str(ckpt) if ckpt else "packaged")
        reacher = load_reacher(env, cfg.reacher, cfg.robot, ckpt, finetuned)
        t0 = time.time()
        cem_dir = out / "cem"
        cem_dir.mkdir(exist_ok=True)
        pool = RolloutPool(EnvSpec(env_id, cfg.robot, "sim", pk, cfg.reacher, ckpt, finetuned),
                           auto_workers(cfg.rollout_workers, cfg.cem_m))
        stack.callback(pool.close)
        for s in steps:
            rep = step_cem(env, s, cfg.prior_noise, cfg.seed, ccfg, reacher, residuals, progress=cfg.progress,
                           pool=pool)
            res = rep.pop("_result")
            rep["history"] = str(save_history(res, cem_dir / f"{s}.history.json"))
            rep["history_plot"] = str(plot_history(res, cem_dir / f"{s}.history.png"))
            save_atomic(rep, cem_dir / f"{s}.json")
            accepted = keep_refined(rep, cfg.residual_min_gain)
            residual = rep["residual_in_keypoint_frame"] if accepted else [0.0, 0.0, 0.0]
            residuals[s] = residual
            cem_reports[s] = {k: rep[k] for k in ("reward_prior", "reward_final", "reward_keypoint", "return_prior",
                                                  "return_final", "return_keypoint",
                                                  "success_prior", "success_final", "success_keypoint",
                                                  "keypoint_error_prior_m", "keypoint_error_final_m", "iterations",
                                                  "rollouts", "wall_time_s")}
            cem_reports[s].update(accepted=accepted, cem_residual=rep["residual_in_keypoint_frame"],
                                  residual_in_keypoint_frame=residual, report=str(cem_dir / f"{s}.json"))
            print(f"[pipeline] cem {s}: reward {rep['reward_prior']:.3f} -> {rep['reward_final']:.3f}, keypoint error "
                  f"{1000 * rep['keypoint_error_prior_m']:.0f} -> {1000 * rep['keypoint_error_final_m']:.0f} mm "
                  f"({rep['wall_time_s']:.0f} s)", flush=True)
        _stage(report, "cem", t0, steps=len(steps), rollout_workers=pool.workers)
    finally:
        stack.close()
        env.close()
    attention = {"format": "roboseek-attention/1", "env": env_id, "robot": cfg.robot, "packages": str(pk),
                 "prior_noise_m": cfg.prior_noise, "steps": cem_reports}
    save_atomic(attention, out / "attention.json")
    report["cem"] = cem_reports

    # 6: both worlds
    report["eval"] = {}
    for world in ("sim", "proxy-real"):
        t0 = time.time()
        ev = evaluate_task(EvalCmd(env=env_id, robot=cfg.robot, world=world, trials=cfg.trials, seed=cfg.eval_seed,
                                   video=(out / "videos") if cfg.video else None, attention=out / "attention.json",
                                   packages_dir=pk if world == "sim" else None, reacher=cfg.reacher, checkpoint=ckpt,
                                   progress=cfg.progress))
        save_atomic(ev, out / f"eval_{world}.json")
        report["eval"][world] = {"success_rate": ev["success_rate"], "step_success": ev["step_success"],
                                 "videos": ev["videos"], "report": str(out / f"eval_{world}.json")}
        _stage(report, f"eval_{world}", t0, success_rate=ev["success_rate"])
    report["wall_time_s"] = round(time.time() - t_all, 1)
    save_atomic(report, out / "report.json")
    return report


def summary(rep: dict) -> str:
    lines = [f"RoboSeek pipeline: {rep['task']} with {rep['robot']} ({rep['wall_time_s'] / 60:.1f} min)"]
    for s, c in rep.get("cem", {}).items():
        lines.append(f"  cem {s:14s} reward {c['reward_prior']:7.3f} -> {c['reward_final']:7.3f}   keypoint error "
                     f"{1000 * c['keypoint_error_prior_m']:5.1f} -> {1000 * c['keypoint_error_final_m']:5.1f} mm"
                     + ("" if c.get("accepted", True) else "   (no better than the keypoint itself: kept that)"))
    for w, e in rep.get("eval", {}).items():
        steps = ", ".join(f"{k} {100 * v:.0f}%" for k, v in e["step_success"].items())
        lines.append(f"  eval {w:10s} success {100 * e['success_rate']:3.0f}%  ({steps})")
        for v in e["videos"]:
            lines.append(f"    video: {v}")
    return "\n".join(lines)
