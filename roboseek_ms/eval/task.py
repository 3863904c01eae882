"""``roboseek eval``: a method on a long-horizon task over N trials, in either world.

``--method roboseek``: the executor (:mod:`roboseek_ms.execute.executor`) runs the task's steps
with each step's keypoint = what perception gives of the trial's scene (the env's keypoint plus
Gaussian noise of ``--perception-noise`` metres per axis; by default none in sim and the world's
observation noise in proxy-real) moved by the step's CEM residual from ``--attention`` (an
attention file written by ``roboseek pipeline``, or one ``roboseek cem`` report). Trial i uses
seed ``seed + i`` (placements, robot noise and, in proxy-real, physics). ``--video DIR`` renders
the first ``--video-trials`` trials offscreen into ``DIR/<world>_trial_<i>.mp4``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from roboseek_ms.utils.io import save_atomic

METHODS = ("roboseek",)


@dataclass(frozen=True)
class EvalCmd:
    """Evaluate a method on a task over N trials in the sim or proxy-real world; write a JSON report."""

    env: str = "RoboSeek-DrawerPlacing-v1"
    robot: str = "kinova_gen3"
    method: str = "roboseek"
    world: str = "sim"
    trials: int = 20
    seed: int = 10_000
    report: Path | None = None
    video: Path | None = None
    """Folder for mp4s of the first --video-trials trials."""
    video_trials: int = 1
    attention: Path | None = None
    """Attention file (per-step CEM residuals); without it the keypoints are perception's."""
    packages_dir: Path | None = None
    """Reconstructed packages for the sim world (``drawer_cabinet/``, ``banana/``)."""
    reacher: str = "ik"
    """ik (scripted IK), auto (the actuator inside the spaces it was trained on, IK elsewhere) or
    actuator. ik is the default: the packaged actuator's training space misses most of this
    task's keypoints, and auto succeeded less often (25 % against 60 % in sim, 20 trials)."""
    checkpoint: Path | None = None
    perception_noise: float | None = None
    progress: bool = True

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"--method: unknown method {self.method!r}; valid: {list(METHODS)}")
        if self.trials < 1:
            raise ValueError(f"--trials must be >= 1, got {self.trials}")
        if self.perception_noise is not None and self.perception_noise < 0:
            raise ValueError(f"--perception-noise must be >= 0 metres, got {self.perception_noise}")
        if self.report is not None and Path(self.report).suffix != ".json":
            raise ValueError(f"--report must name a .json file, got {str(self.report)!r}")


def load_attention(path: Path | None, step_names: list[str]) -> dict[str, list[float]]:
    """Per-step residuals from an attention file or a ``roboseek cem`` report."""
    if path is None:
        return {}
    from roboseek_ms.utils.io import read_json

    d = read_json(Path(path))
    if "steps" in d and isinstance(d["steps"], dict):
        items = d["steps"]
    elif "step" in d and "residual_in_keypoint_frame" in d:
        items = {d["step"]: d}
    else:
        raise ValueError(f"{path}: neither an attention file (field 'steps') nor a cem report (field 'step')")
    out = {}
    for name, entry in items.items():
        if name not in step_names:
            raise KeyError(f"{path}: field 'steps.{name}': unknown step {name!r}; valid steps: {step_names}")
        r = entry.get("residual_in_keypoint_frame") if isinstance(entry, dict) else None
        if r is None or len(r) != 3 or not all(np.isfinite(float(x)) for x in r):
            raise ValueError(f"{path}: field 'steps.{name}.residual_in_keypoint_frame' must be 3 finite numbers, got {r!r}")
        out[name] = [float(x) for x in r]
    return out


def write_video(frames: list[np.ndarray], out: Path, fps: int = 20) -> Path:
    """mp4 from RGB frames, written beside ``out`` and moved into place."""
    from mani_skill.utils.visualization.misc import images_to_video

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".video-", dir=out.parent))
    try:
        images_to_video(frames, str(tmp), "video", fps=fps, verbose=False)
        os.replace(tmp / "video.mp4", out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def evaluate_task(cfg: EvalCmd) -> dict:
    from tqdm.auto import tqdm

    from roboseek_ms.cem.step import load_reacher, make_task_env
    from roboseek_ms.eval.video import check_env_id
    from roboseek_ms.execute.executor import KeypointSource, execute_task

    check_env_id(cfg.env)
    render = cfg.video is not None and cfg.video_trials > 0
    if render:
        from roboseek_ms.utils.render_device import require_render_device

        require_render_device()
    env = make_task_env(cfg.env, cfg.robot, cfg.world, cfg.packages_dir if cfg.world == "sim" else None, render=render)
    t0 = time.time()
    trials, videos = [], []
    try:
        u = env.unwrapped
        residuals = load_attention(cfg.attention, u.step_names)
        reacher = load_reacher(env, cfg.reacher, cfg.robot, cfg.checkpoint)
        noise = cfg.perception_noise if cfg.perception_noise is not None else float(getattr(u, "obs_noise_std", 0.0))
        bar = tqdm(range(cfg.trials), disable=not cfg.progress, desc=f"eval {cfg.world}", unit="trial")
        for i in bar:
            seed = cfg.seed + i
            env.reset(seed=seed)
            frames: list[np.ndarray] = []
            on_step = None
            if render and i < cfg.video_trials:
                frames.append(_frame(env))
                on_step = lambda fr=frames: fr.append(_frame(env))  # noqa: E731
            ks = KeypointSource(residuals, noise, torch.Generator().manual_seed(seed))
            r = execute_task(env, ks, reacher, on_step=on_step)
            trial = {"seed": seed, "success": bool(r["success"][0]),
                     "step_success": {k: bool(v[0]) for k, v in r["step_success"].items()},
                     "step_steps": {o.name: int(o.steps[0]) for o in r["steps"]},
                     "actuator_fraction": {o.name: o.actuator_fraction for o in r["steps"]},
                     "control_steps": r["elapsed_steps"], "drawer_opening_m": float(u.drawer_opening[0])
                     if hasattr(u, "drawer_opening") else None}
            if frames:
                path = write_video(frames, Path(cfg.video) / f"{cfg.world}_trial_{i:03d}.mp4")
                trial["video"] = str(path)
                videos.append(str(path))
            trials.append(trial)
            bar.set_postfix(success=f"{np.mean([t['success'] for t in trials]):.2f}")
        world_params = {k: v for k, v in getattr(u, "world_params", {}).items() if k != "physics"}
    finally:
        env.close()
    names = list(trials[0]["step_success"])
    return {
        "command": "eval",
        "env": cfg.env, "robot": cfg.robot, "method": cfg.method, "world": cfg.world,
        "trials_run": len(trials), "seed": cfg.seed,
        "success_rate": float(np.mean([t["success"] for t in trials])),
        "step_success": {n: float(np.mean([t["step_success"][n] for t in trials])) for n in names},
        "residuals": residuals, "perception_noise_m": noise, "reacher": cfg.reacher,
        "world_params": world_params, "videos": videos,
        "wall_time_s": time.time() - t0,
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
        "trials": trials,
    }


def _frame(env) -> np.ndarray:
    img = env.render()
    img = img[0] if hasattr(img, "ndim") and img.ndim == 4 else img
    return np.asarray(img.cpu() if isinstance(img, torch.Tensor) else img, dtype=np.uint8)


def summary(rep: dict) -> str:
    steps = ", ".join(f"{k} {100 * v:.0f}%" for k, v in rep["step_success"].items())
    return (f"{rep['method']} on {rep['env']} ({rep['world']}, {rep['trials_run']} trials from seed {rep['seed']}): "
            f"success {100 * rep['success_rate']:.0f}%; steps: {steps} ({rep['wall_time_s']:.0f} s)")


def run_eval_cmd(cfg: EvalCmd) -> dict:
    rep = evaluate_task(cfg)
    if cfg.report is not None:
        save_atomic(rep, Path(cfg.report))
    return rep


__all__ = ["EvalCmd", "evaluate_task", "load_attention", "run_eval_cmd", "summary", "write_video"]
