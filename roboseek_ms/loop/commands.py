"""``roboseek cem``: refine one step of a task with CEM in the sim world, and write a JSON report."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from roboseek_ms.cem.history import plot_history, save_history
from roboseek_ms.cem.optimizer import CEMConfig
from roboseek_ms.cem.pool import EnvSpec, RolloutPool, auto_workers
from roboseek_ms.execute.reachers import REACHERS, load_reacher
from roboseek_ms.execute.robot import robot_view
from roboseek_ms.loop.refine_task import refine_task
from roboseek_ms.perception.camera import PerceptionError
from roboseek_ms.rewardgen.reward_file import use_reward_file
from roboseek_ms.tasks.registry import check_env_id, make_task_env
from roboseek_ms.tasks.world import check_world
from roboseek_ms.utils.io import check_output_path, save_atomic

DEFAULT_BUDGET = CEMConfig(m=12, n=1, k=3, max_iters=6, eps=1e-6, noise_std=0.02, noise_decay=0.7, keep_elites=1)
"""The project's CEM budget: 72 rollouts a step, noisy CEM (0.02 m, decaying by 0.7 per iteration)
and one kept elite (``bench/cem_budget.py``: 95 % of a 3 cm prior's runs within 1 cm on a model of a
grasp step's reward, against 84 % with 0.01 m, 0.8 and no elite)."""


@dataclass(frozen=True)
class CemCmd:
    """Refine one step's attention space with CEM in the sim world; write a JSON report."""

    env: str = "RoboSeek-DrawerPlacing-v1"
    robot: str = "kinova_gen3"
    step: str = "grasp_handle"
    pixel_noise: float = 4.0
    """The VLM stand-in's pixel noise (px per axis) for a perceived step's prior."""
    sigma0: float = 0.02
    """The prior attention space's std per axis (m)."""
    seed: int = 0
    world: str = "sim"
    packages_dir: Path | None = None
    """A folder with the task's reconstructed packages (``<object>/asset.json``); the sim world
    needs it (``--world library`` for the ground-truth geometry)."""
    m: int = DEFAULT_BUDGET.m
    n: int = DEFAULT_BUDGET.n
    k: int = DEFAULT_BUDGET.k
    iters: int = DEFAULT_BUDGET.max_iters
    eps: float = DEFAULT_BUDGET.eps
    noise_std: float = DEFAULT_BUDGET.noise_std
    """Noisy CEM's extra std (m), decaying by --noise-decay per iteration; 0 (with
    --keep-elites 0) gives the paper's update."""
    noise_decay: float = DEFAULT_BUDGET.noise_decay
    keep_elites: int = DEFAULT_BUDGET.keep_elites
    """Elites carried, with their returns, into the next iteration's selection (0: none)."""
    reacher: str = "ik"
    """ik (scripted IK), auto (the actuator inside its training spaces, IK elsewhere) or actuator."""
    checkpoint: Path | None = None
    """Actuator checkpoint (default: the packaged one of --robot)."""
    validation_scenes: int = 2
    """Other scenes where the refinement must beat the unrefined keypoint too, to be kept."""
    domain_randomization: bool = False
    """Draw the robot's dynamics and sensing (latency, PD gains, joint friction, encoder, camera
    and depth errors) and the objects' friction and masses anew in each scene of the sim world
    (``RobotGap``'s and ``ObjectGap``'s default ranges), so that the validation scenes ask whether a
    refinement survives a robot that is not the model."""
    rollout_workers: int = -1
    """Worker processes that share each iteration's rollouts with this one (the CPU simulator
    holds one env per process); -1: one per spare core, at most 3; 0: all in this process."""
    rewards: Path | None = None
    """A reward file from ``roboseek reward-gen``: its steps' generated rewards replace the
    hand-written ones (the default); its provenance goes into the report."""
    report: Path | None = None
    """JSON report; the history goes beside it (``<report>.history.json`` and ``.png``)."""
    progress: bool = True

    def __post_init__(self):
        if self.pixel_noise < 0 or self.sigma0 <= 0:
            raise ValueError(f"--pixel-noise must be >= 0 and --sigma0 > 0, got {self.pixel_noise}, {self.sigma0}")
        if self.reacher not in REACHERS:
            raise ValueError(f"--reacher: unknown reacher {self.reacher!r}; valid: {list(REACHERS)}")
        if self.rollout_workers < -1:
            raise ValueError(f"--rollout-workers must be >= -1 (-1: auto), got {self.rollout_workers}")
        check_output_path(self.report)
        check_world(self.world)
        if self.world == "proxy-real":
            raise ValueError("--world proxy-real: CEM refines in the sim world (or 'library'); the proxy-real world "
                             "stands in for the real robot and is never trained on")
        self.cem_config()

    def cem_config(self) -> CEMConfig:
        return CEMConfig(m=self.m, n=self.n, k=self.k, max_iters=self.iters, eps=self.eps, noise_std=self.noise_std,
                         noise_decay=self.noise_decay, keep_elites=self.keep_elites, seed=self.seed)


def run_cem_cmd(cfg: CemCmd) -> dict:
    check_env_id(cfg.env)
    if cfg.domain_randomization and cfg.world != "sim":
        raise ValueError(f"--domain-randomization is the sim world's; --world {cfg.world} has its own physics")
    env = make_task_env(cfg.env, cfg.robot, cfg.world, cfg.packages_dir,
                        domain_randomization=cfg.domain_randomization or None)
    try:
        u = env.unwrapped
        u.step_by_name(cfg.step)
        rewards = use_reward_file(env, cfg.rewards)
        names = u.step_names[: u.step_names.index(cfg.step) + 1]
        reacher = load_reacher(robot_view(env).facts, cfg.reacher, cfg.checkpoint)
        spec = EnvSpec(cfg.env, cfg.robot, cfg.world, cfg.packages_dir, cfg.reacher, cfg.checkpoint,
                       domain_randomization=cfg.domain_randomization, rewards=cfg.rewards)
        with RolloutPool(spec, auto_workers(cfg.rollout_workers, cfg.m * cfg.n)) as pool:
            # the earlier steps run unrefined (their nominal or noise-free perceived keypoints)
            entries, refs = refine_task(env, [cfg.step], cfg.cem_config(), reacher, cfg.seed, cfg.pixel_noise,
                                        cfg.sigma0, pool=pool, progress=cfg.progress,
                                        validation_scenes=cfg.validation_scenes)
            workers = pool.workers
    finally:
        env.close()
    if cfg.step not in refs:
        raise PerceptionError(f"cem {cfg.step!r}: nothing to refine from in the scene of seed {cfg.seed}: "
                              f"{entries[cfg.step]['skipped']}")
    ref = refs[cfg.step]
    rep = {"command": "cem", **ref.report, **entries[cfg.step], "env": cfg.env, "robot": cfg.robot, "world": cfg.world,
           "reacher": cfg.reacher, "rollout_workers": workers, "steps_before": names[:-1], "rewards": rewards,
           "cem_config": cfg.cem_config().as_dict(),
           "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}}
    if cfg.report is not None:
        base = Path(cfg.report).with_suffix("")
        rep["history"] = str(save_history(ref.result, base.with_name(base.name + ".history.json")))
        rep["history_plot"] = str(plot_history(ref.result, base.with_name(base.name + ".history.png")))
        save_atomic(rep, Path(cfg.report))
    return rep


def summary(rep: dict) -> str:
    return (f"{rep['step']} ({rep['source']}, seed {rep['seed']}): return {rep['return_prior']:.3f} -> "
            f"{rep['return_final']:.3f} (unrefined {rep['return_basis']:.3f}), success {rep['success_prior']:.0%} -> "
            f"{rep['success_final']:.0%}, {'kept' if rep['accepted'] else 'not kept'}; {rep['iterations']} iterations, "
            f"{rep['rollouts']} rollouts, {rep['wall_time_s']:.0f} s")
