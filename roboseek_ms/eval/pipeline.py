"""``roboseek pipeline``: the whole RoboSeek loop for a task, from captures to proxy-real videos.

For ``--task T --robot R``, into ``--out`` (stages write their own folders atomically;
``report.json`` at the end), driven by the task's ``SPEC`` (its objects, and how its articulated
objects are captured):

1. **capture**: RGB-D captures of each of the task's library objects (the articulated ones closed
   and opened, the interaction that reveals the joint), CPU renderer, RealSense-style noise;
2. **reconstruct**: rigid objects by TSDF fusion, carving and CoACD; articulated ones as two-link
   packages from the two states;
3. **CEM** per step in the sim world built from those packages (in order; each step starts where
   the refined earlier steps leave the scene): the prior is the VLM stand-in's pixel on the sim
   camera, lifted with depth (perceived steps) or the task's nominal offset (derived steps); the
   refinements go into ``attention.json`` (:mod:`roboseek_ms.keypoints.attention_file`) where
   they beat the unrefined keypoint;
4. **evaluate** the ``roboseek`` method in the sim world and the proxy-real world, ``--trials``
   each, under the boundary (the method sees the robot's camera and joints only), with a video of
   the first trial of each world.
"""

from __future__ import annotations

import contextlib
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from roboseek_ms.cem.history import plot_history, save_history
from roboseek_ms.cem.optimizer import CEMConfig
from roboseek_ms.cem.pool import EnvSpec, RolloutPool, auto_workers
from roboseek_ms.eval.task import EvalCmd, evaluate_task
from roboseek_ms.execute.reachers import REACHERS, load_reacher
from roboseek_ms.execute.robot import robot_view
from roboseek_ms.keypoints.attention_file import write_attention
from roboseek_ms.loop.commands import DEFAULT_BUDGET, CemCmd
from roboseek_ms.loop.actuator_steps import (ACTUATOR_VARIANTS, StepTrainConfig, merge_pools, record_targets,
                                            train_step_actuator, variant_config)
from roboseek_ms.loop.refine_task import MIN_GAIN, nominal_source, refine_task, sim_pointer
from roboseek_ms.policy.checkpoint import packaged_checkpoint
from roboseek_ms.reconstruct.articulation import ArticulationConfig, build_articulated_package, ground_truth_joint
from roboseek_ms.reconstruct.build import reconstruct_capture
from roboseek_ms.reconstruct.capture import CaptureConfig, library_scene, render_capture
from roboseek_ms.reconstruct.metrics import joint_errors
from roboseek_ms.rewardgen.reward_file import use_reward_file
from roboseek_ms.tasks.registry import make_task_env, task_class, task_ids
from roboseek_ms.utils.flags import PositiveInt
from roboseek_ms.utils.io import save_atomic


def tasks() -> dict[str, tuple[str, tuple[str, ...]]]:
    """{short name: (env id, robots)} of every registered long-horizon task."""
    out = {}
    for env_id in task_ids():
        spec = task_class(env_id).SPEC
        out[env_id.removeprefix("RoboSeek-").removesuffix("-v1")] = (env_id, spec.robots)
    return out


@dataclass(frozen=True)
class PipelineCmd:
    """Capture -> reconstruction -> prior -> actuator fine-tuning -> CEM per step -> evaluation in
    both worlds with videos, and a short report."""

    task: str = "DrawerPlacing"
    robot: str = "kinova_gen3"
    out: Path = Path("runs/pipeline")
    seed: int = 0
    """Capture, prior and CEM scene seed; evaluation trials use --eval-seed onwards."""
    views: PositiveInt = 24
    """Views per capture."""
    capture_size: tuple[int, int] = (640, 480)
    pixel_noise: float = CemCmd.pixel_noise
    """The VLM stand-in's pixel noise (px per axis) for the CEM priors and the evaluation."""
    wrong_part_prob: float = 0.1
    """The VLM stand-in's chance of pointing at another part, in the evaluation."""
    prior_file: Path | None = None
    """Pointing answers per step for the evaluations (``roboseek eval --prior-file``) instead of the
    VLM stand-in; CEM's priors in the sim world come from the stand-in on the sim camera."""
    sigma0: float = CemCmd.sigma0
    cem_steps: tuple[str, ...] = ()
    """Steps to refine with CEM (default: all)."""
    cem_m: int = DEFAULT_BUDGET.m
    cem_k: int = DEFAULT_BUDGET.k
    cem_iters: int = DEFAULT_BUDGET.max_iters
    """72 rollouts a step, ``roboseek cem``'s budget: on a model of a grasp step's reward
    (``bench/cem_budget.py``, 3 cm prior) 95 % of runs end within 1 cm. A rollout costs 0.1-2.2 s
    on a 2-core CPU machine."""
    cem_noise_std: float = CemCmd.noise_std
    """Noisy CEM's extra std (m) and its decay per iteration (``roboseek cem``'s defaults)."""
    cem_noise_decay: float = CemCmd.noise_decay
    cem_keep_elites: int = CemCmd.keep_elites
    """Elites carried, with their returns, into the next iteration's selection."""
    validation_scenes: int = 5
    """Scenes (seeds --seed + 1, ...) where a step's refinement must beat the unrefined keypoint too,
    on average, to be kept (0: CEM's own scene only)."""
    domain_randomization: bool = False
    """CEM's sim world draws the robot's dynamics and sensing and the objects' physics anew per
    scene (``roboseek cem --help``), so a refinement must survive them in the validation scenes."""
    residual_min_gain: float = MIN_GAIN
    """A step keeps CEM's refinement only where CEM's mean beats the unrefined keypoint by this
    much on CEM's return, in its scene and in the validation scenes (a twentieth of a grasp: a
    refinement from a flat landscape does not carry over)."""
    no_finetune: bool = False
    """With an actuator reacher: use the packaged actuator as it is for every step, no per-step
    training."""
    finetune_steps: int = StepTrainConfig.dagger_steps
    """Per step: twin steps of DAgger from the IK expert (the imitation warm start)."""
    finetune_ppo_steps: int = StepTrainConfig.ppo_steps
    """Per step: twin steps of batched PPO after DAgger (kept only where it does not lower the
    step's held-out success)."""
    finetune_episodes: PositiveInt = 6
    """Sim-world episodes (seeds --seed + 100, ...) whose executor states and waypoints make each
    step's training ground; the last is held out for the before/after figures."""
    finetune_eval_episodes: PositiveInt = 128
    """Per step: held-out twin episodes of the before/after figures."""
    actuator_variant: str = "full"
    """The per-step actuators' recipe: full, no-dr (trained without domain randomisation and input
    noise: Table 2's "w/o DR") or no-te (raw joint angles: "w/o TE"); the attention file names it."""
    reacher: str = "ik"
    """ik (the default), auto or actuator: what drives the TCP in CEM's rollouts and the trials.
    With auto or actuator each step's actuator is first trained in the step's attention space
    (``--no-finetune``: the packaged one as it is)."""
    rollout_workers: int = -1
    """Processes that share CEM's rollouts with this one (``roboseek cem --help``); -1: auto."""
    rewards: Path | None = None
    """A reward file from ``roboseek reward-gen`` for CEM's rollouts (default: the hand-written
    rewards); its provenance goes into the report and the attention file."""
    trials: PositiveInt = 10
    eval_seed: int = 10_000
    video: bool = True
    reuse: bool = True
    """Keep the captures and packages of an earlier run in --out (they depend on --seed and
    --views only)."""
    overwrite: bool = False
    """Run in an --out folder that holds something other than an earlier pipeline run (its
    captures/, packages/, cem/, videos/ and reports are then replaced)."""
    progress: bool = True

    def __post_init__(self):
        known = tasks()
        if self.task not in known:
            raise ValueError(f"--task: unknown task {self.task!r}; valid: {sorted(known)}")
        if self.reacher not in REACHERS:
            raise ValueError(f"--reacher: unknown reacher {self.reacher!r}; valid: {list(REACHERS)}")
        env_id, robots = known[self.task]
        if self.robot not in robots:
            raise ValueError(f"--robot: {self.task} runs on {list(robots)}, got {self.robot!r}")
        if self.actuator_variant not in ACTUATOR_VARIANTS:
            raise ValueError(f"--actuator-variant: unknown variant {self.actuator_variant!r}; valid: "
                             f"{list(ACTUATOR_VARIANTS)}")
        if self.actuator_variant != "full" and (self.reacher == "ik" or self.no_finetune):
            raise ValueError(f"--actuator-variant {self.actuator_variant}: a variant of the per-step actuators needs "
                             f"--reacher actuator (or auto) and the fine-tuning stage (no --no-finetune)")
        if self.trials < 1 or self.views < 3:
            raise ValueError(f"--trials must be >= 1 and --views >= 3, got {self.trials}, {self.views}")


def _stage(report: dict, name: str, t0: float, **fields) -> None:
    report["stages"][name] = {"seconds": round(time.time() - t0, 1), **fields}
    print(f"[pipeline] {name}: {time.time() - t0:.0f} s " + " ".join(f"{k}={v}" for k, v in fields.items()
                                                                     if isinstance(v, (int, float, str))), flush=True)


def capture_and_reconstruct(cfg: PipelineCmd, report: dict) -> Path:
    """Stages 1-2 for the task's objects; returns the packages folder (``<object>/``)."""

    spec = task_class(tasks()[cfg.task][0]).SPEC
    out = Path(cfg.out)
    pk = out / "packages"
    if cfg.reuse and all((pk / c / "asset.json").exists() for c in spec.objects):
        report["stages"]["capture"] = report["stages"]["reconstruct"] = {"reused": str(pk)}
        print(f"[pipeline] capture, reconstruct: reusing {pk}")
        return pk
    t0 = time.time()
    w, h = cfg.capture_size
    ccfg = CaptureConfig(views=cfg.views, width=w, height=h, seed=cfg.seed)
    caps = out / "captures"
    lib = out / "library"
    shots = []  # (folder, object, qpos)
    for c in spec.objects:
        if c in spec.capture:
            shots += [(f"{c}_closed", c, None), (f"{c}_open", c, {c: spec.capture[c]["qpos"]})]
        else:
            shots.append((c, c, None))
    for sub, c, qpos in shots:
        if (caps / sub).exists():
            shutil.rmtree(caps / sub)
        render_capture(library_scene([c], seed=cfg.seed, library_dir=lib, **({"qpos": qpos} if qpos else {})),
                       caps / sub, ccfg, cfg.progress)
    _stage(report, "capture", t0, views=cfg.views, size=f"{w}x{h}", folder=str(caps))
    t0 = time.time()
    tmp = out / ".packages-tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    metrics = {}
    for c in spec.objects:
        if c in spec.capture:
            art = build_articulated_package(caps / f"{c}_closed", caps / f"{c}_open", tmp / c, c,
                                            ArticulationConfig(template=spec.capture[c]["template"]),
                                            progress=cfg.progress)
            truth = ground_truth_joint(caps / f"{c}_open")
            errors = joint_errors(art["estimate_world"], truth) if truth else {}
            metrics[f"{c}_joint"] = art["joint"]["type"]
            metrics[f"{c}_axis_error_deg"] = errors.get("axis_error_deg")
            metrics[f"{c}_origin_error_mm"] = errors.get("origin_error_mm")
        else:
            rec = reconstruct_capture(caps / c, tmp, names=[c], progress=cfg.progress)
            m = rec["objects"][0]["metrics"]
            metrics[f"{c}_visible_chamfer_mm"] = m.get("visible_chamfer_l1_mm")
            metrics[f"{c}_hulls"] = m.get("hulls")
    if pk.exists():
        shutil.rmtree(pk)
    tmp.rename(pk)
    _stage(report, "reconstruct", t0, packages=str(pk), **metrics)
    return pk


RUN_MARKER = "pipeline.json"
"""Written into --out when a run starts: the folder is a pipeline's (its config and revision)."""


def claim_out(out: Path, overwrite: bool) -> None:
    """Refuse an --out that holds anything but an earlier pipeline run, unless ``overwrite``."""
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} is a file; the pipeline needs a folder")
    ours = (out / RUN_MARKER).exists() or (out / "report.json").exists()
    if out.is_dir() and any(out.iterdir()) and not ours and not overwrite:
        raise FileExistsError(f"--out {out} holds files and no {RUN_MARKER} of an earlier pipeline run; pass "
                              f"--overwrite to let the pipeline replace its captures/, packages/, cem/ and reports there")


def finetune_actuators(cfg: PipelineCmd, env, report: dict) -> dict[str, str]:
    """Stage 3a: with an actuator reacher, each step's actuator trained in the step's attention
    space in the sim world (:mod:`roboseek_ms.loop.actuator_steps`); {step: checkpoint}."""
    if cfg.reacher == "ik" or cfg.no_finetune:
        why = "the IK reacher drives" if cfg.reacher == "ik" else "--no-finetune: the packaged actuator as it is"
        report["stages"]["finetune"] = {"skipped": True, "why": why}
        return {}
    t0 = time.time()
    u = env.unwrapped
    folder = Path(cfg.out) / "actuators"
    folder.mkdir(exist_ok=True)
    source = nominal_source(env, sim_pointer(env, cfg.pixel_noise, seed=cfg.seed), registration=True)
    seeds = [cfg.seed + 100 + i for i in range(cfg.finetune_episodes)]
    saved = folder / "episodes.pt"  # the recording depends on the packages and the seeds only
    episodes = None
    if cfg.reuse and saved.is_file():
        got = torch.load(saved, weights_only=False)
        if got.get("seeds") == seeds and got.get("pixel_noise") == cfg.pixel_noise:
            episodes = got["episodes"]
            print(f"[pipeline] finetune: reusing the recorded episodes in {saved}", flush=True)
    if episodes is None:
        episodes = record_targets(env, source, load_reacher(robot_view(env).facts, "ik"), seeds, progress=cfg.progress)
        tmp = saved.with_suffix(".tmp")
        torch.save({"seeds": seeds, "pixel_noise": cfg.pixel_noise, "episodes": episodes}, tmp)
        tmp.replace(saved)
    held = episodes[-1:] if len(episodes) > 1 else episodes
    train_eps = episodes[:-1] if len(episodes) > 1 else episodes
    tcfg = variant_config(cfg.actuator_variant, dagger_steps=cfg.finetune_steps, ppo_steps=cfg.finetune_ppo_steps,
                          seed=cfg.seed, eval_episodes=cfg.finetune_eval_episodes)
    out, per_step = {}, {}
    for step in u.task_steps:
        rows, held_rows = merge_pools(train_eps, step.name), merge_pools(held, step.name)
        if rows is None or held_rows is None:
            continue
        t1 = time.time()
        ck = folder / f"{step.name}.pt"
        rep = train_step_actuator(cfg.robot, step.name, rows, held_rows, packaged_checkpoint(cfg.robot), ck, tcfg,
                                  progress=cfg.progress)
        rep["seconds"] = round(time.time() - t1, 1)
        save_atomic(rep, folder / f"{step.name}.json")
        out[step.name] = str(ck)
        per_step[step.name] = {k: rep[k] for k in ("before", "after_dagger", "final", "ppo_kept", "seconds")}
        print(f"[pipeline] actuator {step.name}: held-out success {rep['before']['success_rate']:.2f} -> "
              f"{rep['final']['success_rate']:.2f} ({rep['seconds']:.0f} s)", flush=True)
    _stage(report, "finetune", t0, steps=len(out), episodes=len(seeds), variant=cfg.actuator_variant)
    report["stages"]["finetune"]["per_step"] = per_step
    return out


def run_pipeline(cfg: PipelineCmd) -> dict:
    t_all = time.time()
    env_id = tasks()[cfg.task][0]
    out = Path(cfg.out)
    claim_out(out, cfg.overwrite)
    out.mkdir(parents=True, exist_ok=True)
    report: dict = {"command": "pipeline", "task": cfg.task, "env": env_id, "robot": cfg.robot,
                    "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}, "stages": {}}
    save_atomic({"command": "pipeline", "config": report["config"]}, out / RUN_MARKER)
    pk = capture_and_reconstruct(cfg, report)

    # 3: CEM per step, in the sim world of the reconstructed packages
    env = make_task_env(env_id, cfg.robot, "sim", pk, domain_randomization=cfg.domain_randomization or None)
    stack = contextlib.ExitStack()
    try:
        u = env.unwrapped
        report["rewards"] = use_reward_file(env, cfg.rewards)
        steps = list(cfg.cem_steps) or u.step_names
        for s in steps:
            u.step_by_name(s)  # unknown names fail before any work
        ccfg = CEMConfig(m=cfg.cem_m, n=1, k=cfg.cem_k, max_iters=cfg.cem_iters, eps=DEFAULT_BUDGET.eps,
                         noise_std=cfg.cem_noise_std, noise_decay=cfg.cem_noise_decay, keep_elites=cfg.cem_keep_elites,
                         seed=cfg.seed)
        step_checkpoints = finetune_actuators(cfg, env, report)
        reacher = load_reacher(robot_view(env).facts, cfg.reacher, step_checkpoints=step_checkpoints)
        t0 = time.time()
        cem_dir = out / "cem"
        cem_dir.mkdir(exist_ok=True)
        pool = RolloutPool(EnvSpec(env_id, cfg.robot, "sim", pk, cfg.reacher,
                                   domain_randomization=cfg.domain_randomization, rewards=cfg.rewards,
                                   step_checkpoints=step_checkpoints),
                           auto_workers(cfg.rollout_workers, cfg.cem_m))
        stack.callback(pool.close)

        def done(name, ref, entry):
            if ref is None:
                print(f"[pipeline] cem {name}: not refined ({entry['skipped']})", flush=True)
                return
            entry["history"] = str(save_history(ref.result, cem_dir / f"{name}.history.json"))
            entry["history_plot"] = str(plot_history(ref.result, cem_dir / f"{name}.history.png"))
            save_atomic(ref.report, cem_dir / f"{name}.json")
            print(f"[pipeline] cem {name}: return {entry['return_prior']:.3f} -> {entry['return_final']:.3f} "
                  f"({'kept' if entry['accepted'] else 'not kept'}, {entry['wall_time_s']:.0f} s)", flush=True)

        entries, _ = refine_task(env, steps, ccfg, reacher, cfg.seed, cfg.pixel_noise, cfg.sigma0,
                                 cfg.residual_min_gain, pool, cfg.progress, on_step=done,
                                 validation_scenes=cfg.validation_scenes)
        _stage(report, "cem", t0, steps=len(steps), rollout_workers=pool.workers)
    finally:
        stack.close()
        env.close()
    write_attention(out / "attention.json", {"env": env_id, "robot": cfg.robot, "packages": pk.name,
                                             "prior": {"kind": "oracle", "pixel_noise_px": cfg.pixel_noise},
                                             "sigma0_m": cfg.sigma0, "rewards": report["rewards"],
                                             **({"actuators": {k: str(Path(v).relative_to(out))
                                                               for k, v in step_checkpoints.items()},
                                                 "actuator_variant": cfg.actuator_variant}
                                                if step_checkpoints else {})}, entries)
    report["cem"] = entries

    # 4: both worlds, under the boundary
    report["eval"] = {}
    for world in ("sim", "proxy-real"):
        t0 = time.time()
        ev = evaluate_task(EvalCmd(env=env_id, robot=cfg.robot, world=world, trials=cfg.trials, seed=cfg.eval_seed,
                                   video=(out / "videos") if cfg.video else None, attention=out / "attention.json",
                                   packages_dir=pk if world == "sim" else None, reacher=cfg.reacher,
                                   pixel_noise=cfg.pixel_noise, wrong_part_prob=cfg.wrong_part_prob,
                                   prior_file=cfg.prior_file, progress=cfg.progress))
        save_atomic(ev, out / f"eval_{world}.json")
        report["eval"][world] = {"success_rate": ev["success_rate"], "step_success": ev["step_success"],
                                 "keypoint_error_m": ev["keypoint_error_m"], "videos": ev["videos"],
                                 "report": str(out / f"eval_{world}.json")}
        _stage(report, f"eval_{world}", t0, success_rate=ev["success_rate"])
    report["wall_time_s"] = round(time.time() - t_all, 1)
    save_atomic(report, out / "report.json")
    return report


def summary(rep: dict) -> str:
    lines = [f"RoboSeek pipeline: {rep['task']} with {rep['robot']} ({rep['wall_time_s'] / 60:.1f} min; the method "
             f"sees the robot's camera and joints only)"]
    for s, c in rep.get("cem", {}).items():
        if "skipped" in c:
            lines.append(f"  cem {s:14s} ({c['source']}) not refined: {c['skipped']}")
            continue
        lines.append(f"  cem {s:14s} ({c['source']}) return {c['return_prior']:7.3f} -> {c['return_final']:7.3f}"
                     + ("" if c.get("accepted", True) else "   (no better than unrefined: not kept)"))
    for w, e in rep.get("eval", {}).items():
        steps = ", ".join(f"{k} {100 * v:.0f}%" for k, v in e["step_success"].items())
        lines.append(f"  eval {w:10s} success {100 * e['success_rate']:3.0f}%  ({steps})")
        errs = ", ".join(f"{k} {1000 * v['median']:.0f}" for k, v in e.get("keypoint_error_m", {}).items())
        lines.append(f"    median keypoint error (mm, against the ground truth): {errs}")
        for v in e["videos"]:
            lines.append(f"    video: {v}")
    return "\n".join(lines)
