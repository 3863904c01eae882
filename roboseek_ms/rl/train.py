"""``roboseek train``: the actuator on Reach with batched PPO, as the paper trains it."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from roboseek_ms.agents import ROBOT_UIDS
from roboseek_ms.agents.model import robot_model
from roboseek_ms.keypoints.attention import AttentionSpace
from roboseek_ms.policy.actor_critic import ActuatorConfig
from roboseek_ms.policy.checkpoint import check_checkpoint, read_checkpoint
from roboseek_ms.rl.curriculum import RewardCurriculum
from roboseek_ms.rl.imitation import ImitationConfig, pretrain_from_ik
from roboseek_ms.rl.ppo import PPOConfig
from roboseek_ms.rl.runner import OnPolicyRunner, RunnerConfig
from roboseek_ms.rl.vec_env import make_batched_env
from roboseek_ms.tasks.reach import DEFAULT_ATTENTION_SPACES
from roboseek_ms.tasks.reach_twin import KinematicReachEnv, TwinRandomization
from roboseek_ms.utils.io import save_atomic

BACKENDS = ("twin", "auto", "cpu", "gpu")
DEFAULT_NUM_ENVS = {"twin": 1024, "cpu": 4, "gpu": 2048}


@dataclass(frozen=True)
class TrainConfig:
    """Train the actuator on RoboSeek-Reach-v1 with batched PPO (optionally after DAgger)."""

    robot: str = "kinova_gen3"
    """kinova_gen3 or piper."""
    backend: str = "twin"
    """twin: the batched kinematic twin (fast pre-training); auto: ManiSkill physics, physx_cuda
    vector env with CUDA else a multi-process physx_cpu vector env; cpu / gpu to force one."""
    total_steps: int = 2_000_000
    num_envs: int = 0
    """0: per backend (twin 1024, cpu 4, gpu 2048)."""
    num_workers: int = 0
    """CPU vector env processes (0: one per core)."""
    device: str = "auto"
    """Where the policy, PPO and the rollouts compute: auto (the env's device: CUDA with the GPU
    vector env, else the CPU), cpu, cuda, cuda:N."""
    seed: int = 0
    out: Path = Path("runs/actuator")
    """Run folder: config.json, checkpoint.pt, TensorBoard events, report."""
    finetune_from: Path | None = None
    """Start from these weights (a new run: counters, optimiser and RNGs start afresh)."""
    resume: bool = False
    """Continue the run in --out exactly where its last checkpoint left it."""
    arch: str = "transformer"
    joint_encoding: str = "trig"
    embed_dim: int = 48
    num_layers: int = 6
    num_heads: int = 3
    ff_dim: int = 96
    obs_noise_std: float = 0.005
    """Gaussian noise on the network inputs while training (sim2real)."""
    relative_keypoint: bool = False
    """Also feed the keypoint's pose in the TCP frame (see ActuatorConfig.relative_keypoint); with
    --finetune-from a checkpoint without it, its encoder starts at zero."""
    num_steps: int = 32
    num_epochs: int = 4
    num_minibatches: int = 4
    lr: float = 3e-4
    ent_coef: float = 0.0
    gamma: float = 0.97
    init_log_std: float = -1.0
    curriculum: bool = True
    domain_randomization: bool = True
    terminate_on_success: bool = False
    """End training episodes at success? Off: the actuator learns to reach *and hold* (with
    positive per-step rewards, ending on success would teach it to avoid success)."""
    attention_center: tuple[float, float, float] | None = None
    """Centre of the keypoint box (default: the robot's whole tabletop workspace)."""
    attention_half_extents: tuple[float, float, float] | None = None
    pretrain_steps: int = 0
    """Twin steps of DAgger from the IK expert before PPO (the faster path on CPUs; 0: none)."""
    pretrain_envs: int = 256
    pretrain_updates: int = 32
    """Gradient steps per DAgger rollout."""
    pretrain_batch: int = 1024
    pretrain_lr: float = 5e-4
    pretrain_expert_mix: float = 0.3
    """Fraction of pre-training over which the expert's share of executed actions falls to 0."""
    finetune_log_std: float | None = None
    """Set the action log-std to this after pre-training or loading weights (None: keep)."""
    finetune_method: str = "ppo"
    """How the --total-steps on --backend are spent: "ppo", or "dagger" (DAgger from the IK
    expert in the chosen env: on CPUs, the way the packaged actuators were fine-tuned in
    ManiSkill physics)."""
    value_warmup_iters: int = 3
    """PPO iterations that fit only the critic when starting from pre-trained weights."""
    save_every: int = 10
    snapshot_every: int = 0
    """With ``--finetune-method dagger``: also save the weights every this many environment
    steps, as ``snapshots/steps_<N>.pt`` with their steps and wall time in
    ``snapshots/snapshots.json`` (learning curves: ``bench/actuator_ablation.py``); 0: none."""
    progress: bool = True
    threads: int = 0
    """torch threads (0: leave torch's default)."""

    def __post_init__(self):

        if self.robot not in ROBOT_UIDS:
            raise ValueError(f"--robot: unknown robot uid {self.robot!r}; valid: {list(ROBOT_UIDS)}")
        if self.backend not in BACKENDS:
            raise ValueError(f"--backend: unknown {self.backend!r}; valid: {list(BACKENDS)}")
        if self.total_steps < 0 or (self.total_steps == 0 and self.pretrain_steps == 0):
            raise ValueError(f"--total-steps must be >= 1 (or 0 with --pretrain-steps), got {self.total_steps}")
        if self.finetune_method not in ("ppo", "dagger"):
            raise ValueError(f"--finetune-method: unknown {self.finetune_method!r}; valid: ['ppo', 'dagger']")
        if self.resume and self.finetune_from is not None:
            raise ValueError("--resume and --finetune-from exclude each other")
        if self.snapshot_every < 0 or (self.snapshot_every and self.finetune_method != "dagger"):
            raise ValueError(f"--snapshot-every must be >= 0 and needs --finetune-method dagger, got "
                             f"{self.snapshot_every} with {self.finetune_method!r}")


def training_space(cfg: TrainConfig) -> dict:
    """The attention space the run trains on, as plain values (written into its checkpoints, so
    that the executor's reacher knows where the actuator may drive)."""
    space = AttentionSpace.coerce(attention_kwargs(cfg), DEFAULT_ATTENTION_SPACES[cfg.robot])
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(space).items()}


def attention_kwargs(cfg: TrainConfig) -> dict | None:
    out = {}
    if cfg.attention_center is not None:
        out["center_pos"] = tuple(cfg.attention_center)
    if cfg.attention_half_extents is not None:
        out["half_extents"] = tuple(cfg.attention_half_extents)
    return out or None


def make_train_env(cfg: TrainConfig):
    n = cfg.num_envs or DEFAULT_NUM_ENVS.get(cfg.backend, DEFAULT_NUM_ENVS["gpu" if torch.cuda.is_available() else "cpu"])
    if cfg.backend == "twin":

        return KinematicReachEnv(cfg.robot, n, attention_space=attention_kwargs(cfg), seed=cfg.seed,
                                 randomization=TwinRandomization() if cfg.domain_randomization else None,
                                 terminate_on_success=cfg.terminate_on_success)

    if cfg.backend == "auto" and not cfg.num_envs:
        n = DEFAULT_NUM_ENVS["gpu" if torch.cuda.is_available() else "cpu"]
    kwargs = dict(robot_uids=cfg.robot, obs_mode="state_dict", control_mode="pd_joint_delta_pos",
                  attention_space=attention_kwargs(cfg), domain_randomization=cfg.domain_randomization,
                  terminate_on_success=cfg.terminate_on_success)
    extra = {"num_workers": cfg.num_workers} if cfg.num_workers and cfg.backend != "gpu" else {}
    return make_batched_env("RoboSeek-Reach-v1", n, sim_backend=cfg.backend, seed=cfg.seed, **extra, **kwargs)


def train(cfg: TrainConfig) -> dict:

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    ckpt = out / "checkpoint.pt"
    if cfg.resume and not ckpt.exists():
        raise FileNotFoundError(f"--resume: no checkpoint at {ckpt}")
    n_joints = robot_model(cfg.robot).chain.dof
    actuator = ActuatorConfig(num_joints=n_joints, arch=cfg.arch, joint_encoding=cfg.joint_encoding,
                              embed_dim=cfg.embed_dim, num_layers=cfg.num_layers, num_heads=cfg.num_heads,
                              ff_dim=cfg.ff_dim, obs_noise_std=cfg.obs_noise_std, init_log_std=cfg.init_log_std,
                              relative_keypoint=cfg.relative_keypoint)
    ppo = PPOConfig(num_steps=cfg.num_steps, num_epochs=cfg.num_epochs, num_minibatches=cfg.num_minibatches,
                    lr=cfg.lr, ent_coef=cfg.ent_coef, gamma=cfg.gamma)
    curriculum = RewardCurriculum() if cfg.curriculum else RewardCurriculum.constant()
    source = ckpt if cfg.resume else cfg.finetune_from
    state = None
    if source is not None:  # the file, its robot and its network are checked before any env starts
        flag = "--resume" if cfg.resume else "--finetune-from"
        try:
            state = read_checkpoint(source)
            check_checkpoint(state, source, robot=cfg.robot, num_joints=n_joints, actuator=actuator)
        except (ValueError, FileNotFoundError) as e:
            raise type(e)(f"{flag}: {e}") from e
    env = make_train_env(cfg)

    def writer(log_dir):
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(log_dir)

    resolved = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}
    runner = OnPolicyRunner(env, actuator, ppo, curriculum,
                            RunnerConfig(total_steps=cfg.total_steps, log_dir=str(out), seed=cfg.seed,
                                         save_every=cfg.save_every, progress=cfg.progress,
                                         value_warmup_iters=(cfg.value_warmup_iters
                                                             if (cfg.pretrain_steps or cfg.finetune_from) else 0),
                                         extra_config={"train": resolved, "robot": cfg.robot,
                                                       "attention_spaces": [training_space(cfg)]}),
                            writer_factory=writer, device=cfg.device)
    if source is not None:
        try:
            runner.load(source, resume=cfg.resume, state=state)
        except BaseException:
            env.close()
            raise
    t0 = time.time()
    pretrain = None
    try:
        if cfg.pretrain_steps and not cfg.resume:
            pretrain = run_pretraining(cfg, runner)
            runner.save(out / "pretrained.pt")
        if cfg.finetune_log_std is not None and not cfg.resume:
            with torch.no_grad():
                runner.policy.log_std.fill_(cfg.finetune_log_std)
        if cfg.finetune_method == "dagger" and cfg.total_steps > 0:
            last = run_dagger_finetune(cfg, runner, runner.env)
            runner.save(ckpt)
        else:
            last = runner.learn(ckpt)
        if cfg.total_steps == 0:
            runner.save(ckpt)
    finally:
        env.close()
    report = {
        "command": "train", "config": resolved, "robot": cfg.robot, "backend": cfg.backend,
        "device": str(runner.device),
        "num_envs": env.num_envs, "iterations": runner.iteration, "global_step": runner.global_step,
        "wall_time_s": runner.wall_time, "session_wall_s": time.time() - t0, "checkpoint": str(ckpt),
        "last": last,
        "pretrain": pretrain,
    }
    save_atomic(report, out / "train_report.json")
    return report


def run_pretraining(cfg: TrainConfig, runner: OnPolicyRunner) -> dict:

    twin = KinematicReachEnv(cfg.robot, cfg.pretrain_envs, attention_space=attention_kwargs(cfg), seed=cfg.seed + 1,
                             randomization=TwinRandomization() if cfg.domain_randomization else None)
    icfg = ImitationConfig(steps=cfg.pretrain_steps, updates_per_rollout=cfg.pretrain_updates,
                           batch_size=cfg.pretrain_batch, lr=cfg.pretrain_lr,
                           expert_mix_until=cfg.pretrain_expert_mix)
    t = time.time()
    history = pretrain_from_ik(runner.policy, twin, icfg, progress=cfg.progress,
                               generator=torch.Generator().manual_seed(cfg.seed))
    last = history[-1]
    runner.history.append({"pretrain/" + k: v for k, v in last.items()})
    return {"config": icfg.as_dict(), "wall_time_s": time.time() - t, "last": last, "iterations": len(history)}


def run_dagger_finetune(cfg: TrainConfig, runner: OnPolicyRunner, env) -> dict:

    icfg = ImitationConfig(steps=cfg.total_steps, rollout_steps=cfg.num_steps, updates_per_rollout=cfg.pretrain_updates,
                           batch_size=cfg.pretrain_batch, lr=cfg.lr, expert_mix_until=0.0,
                           buffer_size=max(4096, cfg.total_steps), eval_every=10**9)
    t = time.time()
    step0, wall0 = runner.global_step, runner.wall_time
    snapshots: list[dict] = []
    next_mark = [cfg.snapshot_every]

    def snapshot(row: dict) -> None:
        if not cfg.snapshot_every or row["env_steps"] < next_mark[0]:
            return
        while next_mark[0] <= row["env_steps"]:
            next_mark[0] += cfg.snapshot_every
        runner.global_step, runner.wall_time = step0 + row["env_steps"], wall0 + time.time() - t
        folder = Path(cfg.out) / "snapshots"
        path = folder / f"steps_{runner.global_step:08d}.pt"
        runner.save(path)
        snapshots.append({"env_steps": runner.global_step, "wall_time_s": runner.wall_time, "path": path.name,
                          "loss/imitation": row["loss/imitation"]})
        save_atomic({"robot": cfg.robot, "snapshots": snapshots}, folder / "snapshots.json")

    history = pretrain_from_ik(runner.policy, env, icfg, progress=cfg.progress, uid=cfg.robot, seed=cfg.seed,
                               generator=torch.Generator().manual_seed(cfg.seed), evaluate=False,
                               on_iteration=snapshot)
    runner.global_step = step0 + (history[-1]["env_steps"] if history else 0)
    runner.wall_time = wall0 + time.time() - t
    last = {"finetune/" + k: v for k, v in history[-1].items()} if history else {}
    runner.history.append(last)
    return last


def summary(report: dict) -> str:
    last = report["last"] or {}
    sr = last.get("episode/success_rate", float("nan"))
    return (f"trained {report['robot']} on {report['backend']} ({report['num_envs']} envs): {report['global_step']} steps "
            f"in {report['wall_time_s']:.0f} s; last iteration: success {sr:.2f}, mean distance "
            f"{last.get('reward_terms/dist', float('nan')):.4f} m -> {report['checkpoint']}")


if __name__ == "__main__":
    import tyro

    r = train(tyro.cli(TrainConfig))
    print(json.dumps(r["last"], indent=1))
