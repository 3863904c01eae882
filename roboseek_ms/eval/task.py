"""``roboseek eval``: a method on a long-horizon task over N trials in one world, under the boundary.

The harness (this module) owns the env and the judge; the method (:mod:`roboseek_ms.eval.methods`)
gets the robot's view only. Trial i uses seed ``seed + i`` (placements, robot noise, and in
proxy-real the physics and the robot-side gap draw). The pointing prior is the VLM stand-in on the
trial's true image (``--pixel-noise``, ``--wrong-part-prob``) or answers from ``--prior-file``.
Per step the judge records the step's predicate when it ends and the keypoint error: the distance
from the keypoint the method acted at to the step's ground-truth keypoint when the step began.
``--video DIR`` renders the first ``--video-trials`` trials offscreen.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from roboseek_ms.eval.methods import TrialHooks, load_method, method_names
from roboseek_ms.eval.video import write_video
from roboseek_ms.execute.robot import robot_view, true_camera
from roboseek_ms.keypoints.attention_file import read_attention_rewards
from roboseek_ms.perception.camera import PerceptionFailure
from roboseek_ms.perception.pointing import FilePointer, OraclePointer
from roboseek_ms.tasks.registry import check_env_id, make_task_env
from roboseek_ms.tasks.steps import step_keypoint_pose
from roboseek_ms.tasks.world import check_world
from roboseek_ms.utils.io import check_output_path, save_atomic
from roboseek_ms.utils.flags import PositiveInt
from roboseek_ms.utils.render_device import require_render_device


@dataclass(frozen=True)
class EvalCmd:
    """Evaluate a method on a task over N trials in one world; write a JSON report."""

    env: str = "RoboSeek-DrawerPlacing-v1"
    robot: str = "kinova_gen3"
    method: str = "roboseek"
    """roboseek, planner, or any method plugged in through the roboseek_ms.methods entry points."""
    world: str = "proxy-real"
    """proxy-real (the stand-in for the real robot; the default since the sim world needs
    packages), sim (with --packages-dir) or library (ground-truth geometry, sim physics)."""
    trials: PositiveInt = 20
    seed: int = 10_000
    report: Path | None = None
    video: Path | None = None
    """Folder for mp4s of the first --video-trials trials."""
    video_trials: int = 1
    attention: Path | None = None
    """Attention file (``roboseek pipeline``'s): per-step residuals and derived offsets (roboseek)."""
    packages_dir: Path | None = None
    """Reconstructed packages for the sim world."""
    reacher: str = "attention"
    """roboseek's reacher: attention (the default: the attention file's per-step actuators where it
    names them, else IK), ik (scripted IK), auto (the actuator inside its training spaces, IK
    elsewhere) or actuator. The baselines drive their own (IK)."""
    checkpoint: Path | None = None
    prior_file: Path | None = None
    """Pointing answers per step (Embodied-R1's ``<point>[[x, y]]</point>``) instead of the VLM stand-in."""
    pixel_noise: float = 4.0
    """The VLM stand-in's pixel noise, px per image axis (an assumption: see perception.pointing)."""
    wrong_part_prob: float = 0.1
    """The VLM stand-in's chance of pointing at another part of the object."""
    robot_gap: bool = True
    """Proxy-real's robot-side reality gap (tasks.world.RobotGap); --no-robot-gap turns it off."""
    registration: bool = True
    """roboseek: register the attention file's reconstructed packages into each trial's point
    cloud, seeded by the prior (--no-registration: the prior's lifted point alone)."""
    visibility: bool = True
    """roboseek: registration pairs the depth points with the package's surface the camera could
    see (--no-visibility: with all of it, as before the sixteenth session; the residual weights and
    the best-iteration rule stay)."""
    progress: bool = True

    def __post_init__(self):
        if self.method not in method_names():
            raise ValueError(f"--method: unknown method {self.method!r}; valid: {method_names()}")
        check_world(self.world)
        if self.trials < 1:
            raise ValueError(f"--trials must be >= 1, got {self.trials}")
        if self.pixel_noise < 0 or not 0 <= self.wrong_part_prob <= 1:
            raise ValueError(f"--pixel-noise must be >= 0 and --wrong-part-prob in [0, 1], got {self.pixel_noise}, "
                             f"{self.wrong_part_prob}")
        check_output_path(self.report)


def _distractors(env):
    """Other parts of each step's object, world frame: its other keypoints (the wrong parts a VLM
    points at)."""
    u = env.unwrapped

    def f(step, e):
        names = [n for n in u.keypoint_names(step.object) if n != step.keypoint and n not in u.DERIVED_KEYPOINTS.get(step.object, ())]
        p0 = step_keypoint_pose(u, step)[0][e]
        pts = [u.keypoint_pose(step.object, n)[0][e] for n in names]
        return [p.cpu().numpy() for p in pts if float(torch.linalg.norm(p - p0)) >= 0.02]

    return f


class TaskTrials:
    """One evaluation's env, method and prior, run one trial at a time (``run(i)``: trial i, seed
    ``cfg.seed + i``); :func:`evaluate_task` loops over it, ``roboseek benchmark`` calls it per
    trial. A context manager: the env closes on exit."""

    def __init__(self, cfg: EvalCmd):
        check_env_id(cfg.env)
        self.cfg = cfg
        self.render = cfg.video is not None and cfg.video_trials > 0
        if self.render:
            require_render_device()
        kw = {} if cfg.world != "proxy-real" else {"robot_gap": cfg.robot_gap}
        self.env = make_task_env(cfg.env, cfg.robot, cfg.world, cfg.packages_dir if cfg.world == "sim" else None,
                                 render=self.render, **kw)
        self.built_at = time.time()
        try:
            u = self.env.unwrapped
            self.method = load_method(cfg.method, attention=cfg.attention, reacher=cfg.reacher,
                                      checkpoint=cfg.checkpoint, registration=cfg.registration,
                                      visibility=cfg.visibility)
            self.prepared = self.method.prepare(cfg.env, cfg.robot, u.step_names)
            self.file_pointer = FilePointer(cfg.prior_file, u.step_names) if cfg.prior_file is not None else None
        except BaseException:
            self.env.close()
            raise
        self.videos: list[str] = []

    @property
    def task_steps(self):
        """The task's step table (names, gripper modes, budgets)."""
        return self.env.unwrapped.task_steps

    def run(self, i: int) -> dict:
        """Trial ``i``: the trial's record as :func:`evaluate_task` reports it."""
        cfg, env, u = self.cfg, self.env, self.env.unwrapped
        seed = cfg.seed + i
        env.reset(seed=seed)
        frames: list[np.ndarray] = []
        on_step = None
        if self.render and i < cfg.video_trials:
            frames.append(_frame(env))
            on_step = lambda fr=frames: fr.append(_frame(env))  # noqa: E731
        robot = robot_view(env, seed, on_step=on_step)
        pointer = self.file_pointer or OraclePointer(
            lambda st, e: step_keypoint_pose(u, st)[0][e].cpu().numpy(), lambda: true_camera(env),
            cfg.pixel_noise, cfg.wrong_part_prob, _distractors(env), seed=seed)
        truth, judged = {}, {}

        def before(step, truth=truth):
            truth[step.name] = step_keypoint_pose(u, step)[0][0].cpu()

        def after(step, outcome, truth=truth, judged=judged):
            err = float(torch.linalg.norm(torch.tensor(outcome.keypoint_pos[0]) - truth[step.name]))
            judged[step.name] = {"success": bool(step.success(u)[0]), "keypoint_error_m": err,
                                 "control_steps": int(outcome.steps[0]), "held": bool(outcome.held[0]),
                                 "actuator_fraction": outcome.actuator_fraction}

        try:
            out, error = self.method.run_trial(robot, u.task_steps, pointer, TrialHooks(before, after)), None
        except PerceptionFailure as e:  # the robot stops where its perception fails: the trial fails
            out, error = {}, f"{type(e).__name__}: {e}"
        info = u.get_info()
        trial = {"seed": seed, "success": bool(info["success"][0]) and error is None, "error": error,
                 "step_success": {k: v["success"] for k, v in judged.items()}, "steps": judged,
                 "perceived": out.get("perceived", {}), "method_stop": out.get("stopped"),
                 "control_steps": int(u.elapsed_steps.max()),
                 "world_draw": {k: u.world_params[k] for k in ("physics", "robot")}}
        if frames:
            path = write_video(frames, Path(cfg.video) / f"{cfg.method}_{cfg.world}_trial_{i:03d}.mp4")
            trial["video"] = str(path)
            self.videos.append(str(path))
        return trial

    def close(self) -> None:
        self.env.close()

    def __enter__(self) -> "TaskTrials":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def evaluate_task(cfg: EvalCmd) -> dict:
    from tqdm.auto import tqdm

    trials = []
    with TaskTrials(cfg) as tt:
        u = tt.env.unwrapped
        bar = tqdm(range(cfg.trials), disable=not cfg.progress, desc=f"eval {cfg.method} {cfg.world}", unit="trial")
        for i in bar:
            trials.append(tt.run(i))
            bar.set_postfix(success=f"{np.mean([t['success'] for t in trials]):.2f}")
        world_params = {k: v for k, v in u.world_params.items() if k not in ("physics", "robot")}
        prior = tt.file_pointer.error_model() if tt.file_pointer else {
            "kind": "oracle", "pixel_noise_px": cfg.pixel_noise, "wrong_part_prob": cfg.wrong_part_prob}
        names = list(u.step_names)
        prepared, videos, t_built = tt.prepared, tt.videos, tt.built_at
    errs = {n: [t["steps"][n]["keypoint_error_m"] for t in trials if n in t["steps"]] for n in names}
    return {
        "command": "eval", "env": cfg.env, "robot": cfg.robot, "method": cfg.method, "world": cfg.world,
        "trials_run": len(trials), "seed": cfg.seed,
        "perception_failures": sum(t["error"] is not None for t in trials),
        "success_rate": float(np.mean([t["success"] for t in trials])),
        "step_success": {n: float(np.mean([t["step_success"].get(n, False) for t in trials])) for n in names},
        "keypoint_error_m": {n: {"median": float(np.median(v)), "p90": float(np.percentile(v, 90))} for n, v in errs.items() if v},
        "prior": prior, "method_prepared": prepared, "world_params": world_params, "videos": videos,
        "rewards": read_attention_rewards(cfg.attention),
        "wall_time_s": time.time() - t_built,
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
        "trials": trials,
    }


def _frame(env) -> np.ndarray:
    img = env.render()
    img = img[0] if hasattr(img, "ndim") and img.ndim == 4 else img
    return np.asarray(img.cpu() if isinstance(img, torch.Tensor) else img, dtype=np.uint8)


def summary(rep: dict) -> str:
    steps = ", ".join(f"{k} {100 * v:.0f}%" for k, v in rep["step_success"].items())
    errs = ", ".join(f"{k} {1000 * v['median']:.0f}" for k, v in rep.get("keypoint_error_m", {}).items())
    return (f"{rep['method']} on {rep['env']} ({rep['world']}, {rep['trials_run']} trials from seed {rep['seed']}): "
            f"success {100 * rep['success_rate']:.0f}%; steps: {steps}; median keypoint error (mm): {errs} "
            f"({rep['wall_time_s']:.0f} s)")


def run_eval_cmd(cfg: EvalCmd) -> dict:
    rep = evaluate_task(cfg)
    if cfg.report is not None:
        save_atomic(rep, Path(cfg.report))
    return rep


__all__ = ["EvalCmd", "TaskTrials", "evaluate_task", "run_eval_cmd", "summary"]
