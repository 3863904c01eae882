"""Per-step actuator training: the transformer actuator fitted to each task step's attention space,
in the task's scene (the paper, Sec. III-C: the actuator is trained where the step's keypoints lie).

1. :func:`record_targets` runs the task in the sim world with a reference reacher (IK) and records,
   per step, every control step's arm joints and the waypoint then commanded, in the robot base
   frame: where the executor starts reaching from and what it asks for, with the task's objects
   present (transitions, free-space moves, approaches, pulls). Recording reads what the robot
   senses only (:class:`~roboseek_ms.execute.robot.RobotView`).
2. :func:`train_step_actuator` starts from an actuator checkpoint (the packaged one) and trains it
   on the kinematic twin (:class:`~roboseek_ms.tasks.reach_twin.KinematicReachEnv`) with episodes
   drawn from the step's record (:class:`~roboseek_ms.tasks.reach_twin.StartPool`): targets moved
   within the step's attention space (extents from the prior's Sigma0, a cone and a twist), the
   robot's dynamics and 0-3 steps of actuation latency randomised, input noise on. DAgger from an
   IK expert (with the latency-stable gain) warm-starts it; batched PPO with the paper's reward and
   curriculum finishes it, and is kept only where it does not lower held-out success (recorded
   episodes not trained on). The report gives success before, after DAgger and after PPO.
3. The checkpoint records the step's attention spaces (boxes and cones around its waypoints), so the
   executor's reacher knows where it was trained (:func:`~roboseek_ms.execute.reachers.training_spaces`).
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from roboseek_ms.agents.model import robot_model
from roboseek_ms.execute.episode import execute_task
from roboseek_ms.execute.reachers import stable_gain
from roboseek_ms.execute.robot import robot_view, to_base
from roboseek_ms.keypoints.attention import AttentionSpace
from roboseek_ms.policy.actor_critic import actuator_inputs
from roboseek_ms.policy.checkpoint import check_checkpoint, checkpoint_config, checkpoint_weights, read_checkpoint
from roboseek_ms.rl.curriculum import RewardCurriculum
from roboseek_ms.rl.imitation import ImitationConfig, pretrain_from_ik
from roboseek_ms.rl.ppo import PPOConfig
from roboseek_ms.rl.runner import OnPolicyRunner, RunnerConfig
from roboseek_ms.tasks.reach_twin import KinematicReachEnv, StartPool, TwinRandomization
from roboseek_ms.utils.geometry import quat_to_matrix


# ------------------------------------------------------------------------------ recording
class RecordingReacher:
    """Wraps a reacher; records each control step's arm joints and the commanded waypoint (base
    frame) under the step now running (:meth:`set_step`, the harness's ``before_step``)."""

    def __init__(self, inner):
        self.inner = inner
        self.step: str | None = None
        self.rows: dict[str, list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]] = {}

    def set_step(self, step) -> None:
        self.step = getattr(step, "name", step)
        if hasattr(self.inner, "set_step"):
            self.inner.set_step(step)

    def arm_action(self, robot, pos, quat):
        pb, qb = to_base(robot.facts, pos.cpu().float(), quat.cpu().float())
        q = robot.joint_positions()[:, : robot.facts.dof].cpu().float()
        self.rows.setdefault(self.step or "?", []).append((q.clone(), pb.clone(), qb.clone()))
        return self.inner.arm_action(robot, pos, quat)

    def __getattr__(self, name):  # reset, set_via, unreachable, covers, last_used
        return getattr(self.inner, name)

    def pools(self) -> dict[str, dict[str, torch.Tensor]]:
        """Per step: ``qpos`` [M, n], ``key_pos`` [M, 3], ``key_quat`` [M, 4] and ``first`` [M]
        (the row where its waypoint was first commanded: where a reach starts from afar)."""
        out = {}
        for step, rows in self.rows.items():
            q, p, r = (torch.cat([row[i] for row in rows]) for i in range(3))
            key = torch.stack([torch.cat([row[1], row[2]], -1) for row in rows])  # [T, N, 7]
            first = torch.ones(key.shape[:2], dtype=torch.bool)
            first[1:] = (key[1:] - key[:-1]).abs().amax(-1) > 1e-6
            out[step] = {"qpos": q, "key_pos": p, "key_quat": r, "first": first.reshape(-1)}
        return out


def record_targets(env, source, reacher, seeds, steps=None, progress: bool = False) -> list[dict]:
    """Run ``env``'s task steps (or ``steps``) from a reset at each seed with ``reacher`` and the
    keypoint ``source``; one dict of per-step pools (:meth:`RecordingReacher.pools`) per episode."""
    from tqdm.auto import tqdm

    u = env.unwrapped
    steps = list(steps if steps is not None else u.task_steps)
    episodes = []
    for seed in tqdm(list(seeds), desc="recording", unit="episode", disable=not progress):
        env.reset(seed=int(seed))
        rec = RecordingReacher(reacher)
        robot = robot_view(env, int(seed))
        execute_task(robot, steps, source, rec)
        episodes.append(rec.pools())
    return episodes


def merge_pools(episodes: list[dict], step: str) -> dict[str, torch.Tensor] | None:
    """One step's rows over episodes (``first`` derived from consecutive rows where a record of
    one env lacks it)."""
    rows = [dict(e[step]) for e in episodes if step in e]
    if not rows:
        return None
    for r in rows:
        if "first" not in r:
            key = torch.cat([r["key_pos"], r["key_quat"]], -1)
            first = torch.ones(len(key), dtype=torch.bool)
            first[1:] = (key[1:] - key[:-1]).abs().amax(-1) > 1e-6
            r["first"] = first
    return {k: torch.cat([r[k] for r in rows]) for k in rows[0]}


# ------------------------------------------------------------------------------ attention space
def step_spaces(pool: dict[str, torch.Tensor], jitter: tuple[float, float, float], cone: float,
                cell: float = 0.08, max_spaces: int = 12) -> list[AttentionSpace]:
    """The step's attention spaces in the base frame: boxes over the recorded waypoints (clustered on
    a ``cell`` grid), widened by the jitter, each with the cone of its waypoints' approach axes."""
    pos, quat = pool["key_pos"].double(), pool["key_quat"].double()
    keys = torch.floor(pos / cell).long()
    uniq, inv = torch.unique(keys, dim=0, return_inverse=True)
    spaces = []
    for k in range(len(uniq)):
        m = inv == k
        p, q = pos[m], quat[m]
        lo, hi = p.amin(0), p.amax(0)
        center = (lo + hi) / 2
        half = (hi - lo) / 2 + torch.tensor(jitter, dtype=torch.float64)
        q0 = q[0] / q[0].norm()
        z0 = quat_to_matrix(q0)[:, 2]
        tilt = torch.acos((quat_to_matrix(q)[..., :, 2] @ z0).clamp(-1, 1)).max().item()
        spaces.append(AttentionSpace(tuple(center.tolist()), tuple(q0.tolist()), tuple(half.tolist()),
                                     min(math.pi, tilt + cone), math.pi))
    spaces.sort(key=lambda s: -math.prod(s.half_extents))
    return spaces[:max_spaces]


def jitter_from_prior(prior_std, scale: float = 2.0, lo: float = 0.01, hi: float = 0.05) -> tuple[float, float, float]:
    """Position jitter (m per axis) from the step's prior: ``scale`` times its standard deviations
    (Sigma0), clamped to [lo, hi]."""
    std = [float(s) for s in (prior_std if prior_std is not None else (0.01, 0.01, 0.01))][:3]
    return tuple(min(hi, max(lo, scale * s)) for s in std)


# ------------------------------------------------------------------------------ training
@dataclass(frozen=True)
class StepTrainConfig:
    """Budget and randomisation of one step's actuator training (twin steps)."""

    dagger_steps: int = 131_072
    """(The budget of docs/actuator-in-the-loop.md's figures: 2-3 min a step on 2 idle cores.)"""
    ppo_steps: int = 16_384
    num_envs: int = 64
    rollout_steps: int = 16
    dagger_lr: float = 2e-4
    dagger_clear_expert: bool = True
    """The IK expert's goals keep the arm's joint-space path out of the table, as the scripted
    reacher's do in physics (``ImitationConfig.clear_expert``). Without it the handle grasp's
    actuator reached 96 % of its twin targets and in physics dragged the hand along the table top:
    its path from the rest pose ran the TCP 5 cm under it."""
    dagger_replan_every: int = 1
    """The IK expert's goal re-solved from the current joints every this many steps (0: once per
    episode; :class:`~roboseek_ms.rl.imitation.ImitationConfig`). Measured on the handle grasp's
    reach from the rest pose (65,536 steps): once per episode, 0 % at 1 cm (the learner pushed into
    a joint limit 28.6 mm short, averaging labels towards two IK branches); every step, 50 %,
    median 9.5 mm."""
    dagger_updates: int = 8
    """Gradient steps (512 samples each) per DAgger rollout of ``num_envs x rollout_steps``."""
    dagger_expert_mix: float = 0.3
    """Share of DAgger over which the expert's share of executed actions falls from 1 to 0."""
    ppo_lr: float = 1e-5
    ppo_num_steps: int = 32
    ppo_log_std: float | None = -2.3
    """The action log-std PPO explores with (None: the checkpoint's; the packaged actuators carry
    -1, a std of 0.37 of the action range, made for learning from scratch)."""
    ppo_value_warmup: int = 10
    """(At most half the PPO iterations: the actor must get some.)"""
    ppo_critic_lr: float = 1e-3
    ppo_value_trunk_grad: bool = False
    """PPO iterations that fit only the critic first (the imitation-trained checkpoint has none)."""
    ppo_curriculum: str = "late"
    """"paper": the reward curriculum from coarse to fine over the PPO steps, as from scratch;
    "late": its final (precision) weights throughout, for an actuator that already reaches."""
    latency: tuple[int, int] = (0, 3)
    domain_randomization: bool = True
    """Twin dynamics and latency randomised per episode (off: the `w/o DR` ablation; also no input noise)."""
    pos_jitter: tuple[float, float, float] = (0.02, 0.02, 0.02)
    cone: float = 0.1
    twist: float = 0.1
    joint_encoding: str | None = None
    """None: the checkpoint's; "raw": joint angles instead of (sin, cos) (the `w/o TE` ablation;
    from a (sin, cos) checkpoint the joint encoder's first layer starts afresh, the rest is kept)."""
    first_share: float = 0.5
    """Share of episodes that start where a waypoint was first commanded (a reach from afar: the
    executor's long moves, such as the turn from the rest pose to a side grasp, are few of the
    recorded control steps; with uniform draws the actuator learnt them last and stalled 2-4 cm
    short)."""
    eval_episodes: int = 128
    eval_steps: int = 80
    seed: int = 0
    threads: int = 0

    def __post_init__(self):
        for name in ("dagger_steps", "ppo_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"StepTrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.joint_encoding not in (None, "trig", "raw"):
            raise ValueError(f"StepTrainConfig.joint_encoding must be None, 'trig' or 'raw', got {self.joint_encoding!r}")
        if self.ppo_curriculum not in ("paper", "late"):
            raise ValueError(f"StepTrainConfig.ppo_curriculum must be 'paper' or 'late', got {self.ppo_curriculum!r}")
        if self.num_envs < 1 or self.eval_episodes < 1:
            raise ValueError(f"StepTrainConfig: num_envs and eval_episodes must be >= 1, got {self.num_envs}, "
                             f"{self.eval_episodes}")


ACTUATOR_VARIANTS = {"full": {}, "no-dr": {"domain_randomization": False}, "no-te": {"joint_encoding": "raw"}}
"""Table 2's actuator variants as :class:`StepTrainConfig` fields: ``full`` (the recipe), ``no-dr``
(no latency or dynamics draws, no input noise: the paper's "w/o DR") and ``no-te`` (raw joint
angles instead of their (sin, cos): "w/o TE")."""


def variant_config(variant: str, **fields) -> StepTrainConfig:
    """The per-step training config of an actuator variant (:data:`ACTUATOR_VARIANTS`)."""
    if variant not in ACTUATOR_VARIANTS:
        raise ValueError(f"actuator variant {variant!r}; valid: {list(ACTUATOR_VARIANTS)}")
    return StepTrainConfig(**{**fields, **ACTUATOR_VARIANTS[variant]})


def _randomization(cfg: StepTrainConfig) -> TwinRandomization | None:
    return TwinRandomization(latency=tuple(cfg.latency)) if cfg.domain_randomization else None


def _pool(rows: dict, cfg: StepTrainConfig) -> StartPool:
    weights = None
    if "first" in rows and cfg.first_share > 0 and bool(rows["first"].any()) and not bool(rows["first"].all()):
        first = rows["first"].bool()
        weights = torch.where(first, cfg.first_share / first.sum(), (1 - cfg.first_share) / (~first).sum())
    return StartPool(rows["qpos"], rows["key_pos"], rows["key_quat"], tuple(cfg.pos_jitter), cfg.cone, cfg.twist,
                     weights)


TABLE_MARGIN = 0.005
"""m: a link origin this far under the table top (z = 0 in the base frame) went through the table."""


@torch.no_grad()
def pool_success(policy, uid: str, pool: StartPool, cfg: StepTrainConfig, seed: int = 10_007) -> dict:
    """Deterministic reaching on ``cfg.eval_episodes`` episodes drawn from ``pool`` (latency and
    dynamics randomised as in training): success (1 cm, 0.1 rad, at some step, without any link
    having passed through the table top on the way: the twin has no table, physics has), the share
    that passed through the table, and the median closest position error."""
    n = cfg.eval_episodes
    chain = robot_model(uid).chain
    through = torch.zeros(n, dtype=torch.bool)
    env = KinematicReachEnv(uid, n, randomization=_randomization(cfg), seed=seed, start_pool=pool,
                            max_episode_steps=cfg.eval_steps + 1, terminate_on_success=False)
    obs, info = env.reset(seed=seed)
    ok = torch.zeros(n, dtype=torch.bool)
    best = torch.full((n,), float("inf"))
    was = policy.training
    policy.eval()
    for _ in range(cfg.eval_steps):
        a = policy(actuator_inputs(obs, env.n))[0]
        obs, _, _, _, info = env.step(torch.cat([a.clamp(-1, 1), torch.ones(n, 1)], -1))
        links = chain.forward(env.q[:, : chain.dof].double(), all_links=True)
        z = torch.stack([t[:, 2, 3] for name, t in links.items() if name != chain.root], -1)
        through |= (z < -TABLE_MARGIN).any(-1)
        ok |= info["success"] & ~through
        best = torch.minimum(best, info["position_error"])
    policy.train(was)
    return {"success_rate": float(ok.float().mean()), "median_error_m": float(best.median()),
            "through_table_rate": float(through.float().mean()), "episodes": n}


def train_step_actuator(uid: str, step: str, train_rows: dict, heldout_rows: dict, checkpoint: Path, out: Path,
                        cfg: StepTrainConfig = StepTrainConfig(), progress: bool = False) -> dict:
    """Fine-tune ``checkpoint`` for ``step`` (module docstring); writes ``out`` (a checkpoint whose
    ``attention_spaces`` are the step's) and returns the report."""
    threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        return _train(uid, step, train_rows, heldout_rows, checkpoint, out, cfg, progress)
    finally:
        torch.set_num_threads(threads)


def _train(uid, step, train_rows, heldout_rows, checkpoint, out, cfg, progress) -> dict:
    state = read_checkpoint(checkpoint)
    n_joints = train_rows["qpos"].shape[1]
    check_checkpoint(state, checkpoint, robot=uid, num_joints=n_joints)
    actuator = checkpoint_config(state, checkpoint)
    base_cfg = actuator
    if not cfg.domain_randomization:
        actuator = type(actuator)(**{**actuator.as_dict(), "obs_noise_std": 0.0})
    if cfg.joint_encoding is not None:
        actuator = type(actuator)(**{**actuator.as_dict(), "joint_encoding": cfg.joint_encoding})
    train_pool, held_pool = _pool(train_rows, cfg), _pool(heldout_rows, cfg)
    spaces = step_spaces(train_rows, tuple(cfg.pos_jitter), cfg.cone)
    gain = stable_gain() if cfg.domain_randomization and cfg.latency[1] > 0 else stable_gain(max(0, cfg.latency[1]))
    twin = KinematicReachEnv(uid, cfg.num_envs, randomization=_randomization(cfg), seed=cfg.seed, start_pool=train_pool,
                             terminate_on_success=False, expert_gain=gain)
    ppo = PPOConfig(num_steps=cfg.ppo_num_steps, num_epochs=4, num_minibatches=4, lr=cfg.ppo_lr, gamma=0.97,
                    critic_lr=cfg.ppo_critic_lr, value_trunk_grad=cfg.ppo_value_trunk_grad)
    curriculum = RewardCurriculum() if cfg.ppo_curriculum == "paper" else RewardCurriculum.constant()
    runner = OnPolicyRunner(twin, actuator, ppo, curriculum,
                            RunnerConfig(total_steps=cfg.ppo_steps, log_dir=str(Path(out).parent / f".{step}-ppo"),
                                         seed=cfg.seed, save_every=10**9, progress=progress,
                                         value_warmup_iters=min(cfg.ppo_value_warmup,
                                                                max(1, cfg.ppo_steps // (cfg.ppo_num_steps * cfg.num_envs)) // 2),
                                         extra_config={"robot": uid, "step": step, "step_training": asdict(cfg),
                                                       "attention_spaces": [_space_dict(s) for s in spaces]}),
                            device="cpu")
    if actuator.joint_encoding == base_cfg.joint_encoding:
        runner.load(checkpoint, resume=False, state=state)
    else:  # another joint encoding: all but the joint encoder's first layer carries over
        weights = {k: v for k, v in checkpoint_weights(state).items() if not k.startswith("joint_encoder.0.")}
        missing, unexpected = runner.policy.load_state_dict(weights, strict=False)
        if set(missing) != {"joint_encoder.0.weight", "joint_encoder.0.bias"} or unexpected:
            raise ValueError(f"checkpoint {checkpoint}: weights do not fit a {actuator.joint_encoding!r}-encoded "
                             f"actuator (missing {missing[:4]}, unexpected {unexpected[:4]})")
    report = {"step": step, "robot": uid, "from": str(checkpoint), "config": asdict(cfg),
              "train_rows": len(train_pool), "heldout_rows": len(held_pool), "expert_gain": gain,
              "attention_spaces": [_space_dict(s) for s in spaces]}
    t0 = time.perf_counter()
    report["before"] = pool_success(runner.policy, uid, held_pool, cfg)
    if cfg.dagger_steps:
        icfg = ImitationConfig(steps=cfg.dagger_steps, rollout_steps=cfg.rollout_steps, lr=cfg.dagger_lr,
                               batch_size=512, updates_per_rollout=cfg.dagger_updates, expert_mix_until=cfg.dagger_expert_mix,
                               buffer_size=max(8192, cfg.dagger_steps), replan_every=cfg.dagger_replan_every,
                               clear_expert=cfg.dagger_clear_expert)
        hist = pretrain_from_ik(runner.policy, twin, icfg, progress=progress, uid=uid, seed=cfg.seed,
                                generator=torch.Generator().manual_seed(cfg.seed), evaluate=False)
        report["dagger_loss"] = hist[-1]["loss/imitation"] if hist else None
    report["dagger_wall_s"] = time.perf_counter() - t0
    report["after_dagger"] = pool_success(runner.policy, uid, held_pool, cfg)
    t1 = time.perf_counter()
    report["ppo_kept"] = False
    if cfg.ppo_steps:
        kept = copy.deepcopy(runner.policy.state_dict())
        if cfg.ppo_log_std is not None:
            with torch.no_grad():
                runner.policy.log_std.fill_(cfg.ppo_log_std)
        runner._obs = None
        last = runner.learn(Path(out).parent / f".{step}-ppo" / "checkpoint.pt")
        report["ppo_last"] = {k: float(v) for k, v in last.items() if isinstance(v, (int, float))}
        report["ppo_iterations"] = runner.iteration
        report["ppo_actor_iterations"] = runner.iteration - runner.cfg.value_warmup_iters
        report["after_ppo"] = pool_success(runner.policy, uid, held_pool, cfg)
        if report["after_ppo"]["success_rate"] >= report["after_dagger"]["success_rate"]:
            report["ppo_kept"] = True
        else:  # PPO lowered held-out success: the DAgger weights stay
            runner.policy.load_state_dict(kept)
    report["ppo_wall_s"] = time.perf_counter() - t1
    report["final"] = report["after_ppo"] if report["ppo_kept"] else report["after_dagger"]
    report["wall_time_s"] = time.perf_counter() - t0
    runner.history.append({"step_training": {k: v for k, v in report.items() if k != "attention_spaces"}})
    runner.save(out)
    return report


def _space_dict(s: AttentionSpace) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(s).items()}
