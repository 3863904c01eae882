"""A batched pure-torch kinematic twin of RoboSeek-Reach-v1, for fast actuator pre-training.

Same observations, reward terms, success predicate and batched contract as the ManiSkill env
behind a vector env (same-step partial resets, ``final_observation``/``final_info``), at tens of
thousands of steps a second on a CPU. Joint motion follows a first-order model of the simulated
PD drive under ``pd_joint_delta_pos``, fitted per joint on ManiSkill rollouts (bench note in
``twin_dynamics``): ``dq_t = beta * (a_t * delta_limit) + rho * dq_{t-1}``. With domain
randomisation beta and rho are scaled per episode, so the policy does not overfit the model.
The packaged actuators are fine-tuned and always judged in ManiSkill physics.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from roboseek_ms.agents import agent_class
from roboseek_ms.agents.base import CONTROL_FREQ
from roboseek_ms.agents.model import robot_model
from roboseek_ms.keypoints.attention import AttentionSpace
from roboseek_ms.tasks.reach import DEFAULT_ATTENTION_SPACES
from roboseek_ms.tasks.rewards import ReachRewardWeights, reach_reward, reach_reward_terms
from roboseek_ms.utils.geometry import matrix_to_quat, quat_mul

# Fitted by least squares on 400 ManiSkill steps of random held actions per robot (relative
# error of the fit: 0.1-9 %, Piper joint 5: 24 %).
TWIN_DYNAMICS = {
    "kinova_gen3": ((0.449, 0.498, 0.497, 0.637, 0.822, 0.832, 0.938), (0.179, 0.145, 0.092, 0.074, 0.010, 0.009, 0.0)),
    "piper": ((0.737, 0.530, 0.636, 0.890, 0.741, 0.942), (0.010, 0.085, 0.086, 0.052, 0.156, 0.021)),
}


@dataclass(frozen=True)
class TwinRandomization:
    beta_scale: tuple[float, float] = (0.8, 1.2)
    rho_delta: tuple[float, float] = (-0.05, 0.05)
    init_qvel_std: float = 0.05  # rad per control step carried into the first step
    latency: tuple[int, int] = (0, 0)
    """Control steps between a command and the drive applying it, drawn per episode in this
    closed range (the proxy-real robot gap draws 1-3, ``tasks/world.py``)."""

    def __post_init__(self):
        lo, hi = self.latency
        if not (0 <= int(lo) <= int(hi)):
            raise ValueError(f"TwinRandomization.latency must be 0 <= low <= high, got {self.latency!r}")


@dataclass(frozen=True)
class StartPool:
    """Where a step's reaching starts and what it reaches for, recorded from the executor in the
    task's scene (:mod:`roboseek_ms.loop.actuator_steps`): arm joints ``qpos`` [M, n] and the
    waypoint then commanded, ``key_pos`` [M, 3] and ``key_quat`` [M, 4] (wxyz), in the robot base
    frame. An episode starts from one row at random; its target is the row's waypoint moved
    uniformly within ``pos_jitter`` (m, per axis, in the base frame), tilted within ``cone`` and
    twisted within ``twist`` (rad, about the waypoint's own axes): the step's attention space
    around what the executor asks for."""

    qpos: torch.Tensor
    key_pos: torch.Tensor
    key_quat: torch.Tensor
    pos_jitter: tuple[float, float, float] = (0.02, 0.02, 0.02)
    cone: float = 0.1
    twist: float = 0.1

    def __post_init__(self):
        m = self.qpos.shape[0]
        if m == 0 or self.key_pos.shape != (m, 3) or self.key_quat.shape != (m, 4):
            raise ValueError(f"StartPool: qpos [M, n], key_pos [M, 3] and key_quat [M, 4] with M >= 1, got "
                             f"{list(self.qpos.shape)}, {list(self.key_pos.shape)}, {list(self.key_quat.shape)}")
        for name in ("qpos", "key_pos", "key_quat"):
            if not torch.isfinite(getattr(self, name)).all():
                raise ValueError(f"StartPool.{name} holds non-finite values")

    def __len__(self) -> int:
        return self.qpos.shape[0]

    def sample(self, idx: torch.Tensor, generator: torch.Generator):
        """Rows ``idx`` [b]: their qpos and jittered targets."""
        b = len(idx)
        delta = AttentionSpace((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), tuple(self.pos_jitter), self.cone, self.twist)
        dp, dq = delta.sample(b, generator)
        q = quat_mul(self.key_quat[idx].float(), dq)
        return self.qpos[idx].float(), self.key_pos[idx].float() + dp, q / q.norm(dim=-1, keepdim=True)


class KinematicReachEnv:
    """``num_envs`` Reach episodes of robot ``uid`` in torch (CPU)."""

    def __init__(self, uid: str, num_envs: int, attention_space: AttentionSpace | dict | None = None,
                 max_episode_steps: int = 100, success_pos_tol: float = 0.01, success_rot_tol: float = 0.1,
                 robot_init_qpos_noise: float = 0.02, randomization: TwinRandomization | None = TwinRandomization(),
                 terminate_on_success: bool = True, seed: int = 0, start_pool: StartPool | None = None,
                 expert_gain: float = 1.0):

        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        agent_cls = agent_class(uid)
        self.uid, self.num_envs = uid, num_envs
        self.model = robot_model(uid)
        self.n = self.model.chain.dof
        self.attention_space = AttentionSpace.coerce(attention_space, DEFAULT_ATTENTION_SPACES[uid])
        self.max_episode_steps = max_episode_steps
        self.success_pos_tol, self.success_rot_tol = success_pos_tol, success_rot_tol
        self.noise = robot_init_qpos_noise
        self.randomization = randomization
        self.terminate_on_success = terminate_on_success
        self.start_pool = start_pool
        self.expert_gain = float(expert_gain)
        """The gain an IK expert labelling this env's states should use (DAgger): 1 reaches in
        one step without latency; with latency the delayed loop needs less (``stable_gain``)."""
        if start_pool is not None and start_pool.qpos.shape[1] != self.model.chain.dof:
            raise ValueError(f"StartPool: qpos has {start_pool.qpos.shape[1]} joints, {uid} has {self.model.chain.dof}")
        self.reward_weights = ReachRewardWeights()  # the env's own reward, as Reach-v1's default
        self.device = torch.device("cpu")
        self.delta = torch.as_tensor(agent_cls.arm_delta_limit, dtype=torch.float32)
        self.rest = torch.as_tensor(agent_cls.keyframes["rest"].qpos[: self.n], dtype=torch.float32)
        beta, rho = TWIN_DYNAMICS[uid]
        self.beta0, self.rho0 = torch.tensor(beta), torch.tensor(rho)
        self.lower, self.upper = self.model.lower.float(), self.model.upper.float()
        self.action_dim = self.n + 1  # arm + gripper (ignored), as pd_joint_delta_pos
        self.generator = torch.Generator().manual_seed(seed)
        N, n = num_envs, self.n
        self.q = torch.zeros(N, n)
        self.dq = torch.zeros(N, n)
        self.beta = torch.zeros(N, n)
        self.rho = torch.zeros(N, n)
        self.key_pos = torch.zeros(N, 3)
        self.key_quat = torch.zeros(N, 4)
        self.last_action = torch.zeros(N, self.action_dim)
        self.prev_action = torch.zeros(N, self.action_dim)
        self.elapsed = torch.zeros(N, dtype=torch.long)
        max_lat = int(randomization.latency[1]) if randomization is not None else 0
        self.queue = torch.zeros(N, max_lat + 1, n)  # commanded arm steps, newest first
        self.latency = torch.zeros(N, dtype=torch.long)

    # ------------------------------------------------------------------ helpers
    def _rand(self, *shape):
        return torch.rand(*shape, generator=self.generator)

    def _reset_idx(self, idx: torch.Tensor, options: dict | None = None):
        b = len(idx)
        if b == 0:
            return
        pool_rows = None
        if self.start_pool is not None and not (options and "keypoint_pos" in options):
            rows = torch.randint(len(self.start_pool), (b,), generator=self.generator)
            q0, pool_pos, pool_quat = self.start_pool.sample(rows, self.generator)
            self.q[idx] = torch.minimum(torch.maximum(q0 + torch.randn(b, self.n, generator=self.generator) * self.noise,
                                                      self.lower), self.upper)
            pool_rows = (pool_pos, pool_quat)
        else:
            self.q[idx] = self.rest + torch.randn(b, self.n, generator=self.generator) * self.noise
        r = self.randomization
        self.queue[idx] = 0
        if r is not None and r.latency[1] > 0:
            lo, hi = int(r.latency[0]), int(r.latency[1])
            self.latency[idx] = torch.randint(lo, hi + 1, (b,), generator=self.generator)
        else:
            self.latency[idx] = 0
        if r is not None:
            lo, hi = r.beta_scale
            self.beta[idx] = self.beta0 * (lo + (hi - lo) * self._rand(b, self.n))
            lo, hi = r.rho_delta
            self.rho[idx] = (self.rho0 + lo + (hi - lo) * self._rand(b, self.n)).clamp(0, 0.9)
            self.dq[idx] = torch.randn(b, self.n, generator=self.generator) * r.init_qvel_std
        else:
            self.beta[idx], self.rho[idx], self.dq[idx] = self.beta0, self.rho0, 0.0
        if options and "keypoint_pos" in options:
            self.key_pos[idx] = torch.as_tensor(options["keypoint_pos"], dtype=torch.float32).reshape(b, 3)
            self.key_quat[idx] = torch.as_tensor(options["keypoint_quat"], dtype=torch.float32).reshape(b, 4)
        elif pool_rows is not None:
            self.key_pos[idx], self.key_quat[idx] = pool_rows
        else:
            p, q = self.attention_space.sample(b, self.generator)
            self.key_pos[idx], self.key_quat[idx] = p, q
        self.last_action[idx] = 0
        self.prev_action[idx] = 0
        self.elapsed[idx] = 0

    def tcp_pose(self) -> tuple[torch.Tensor, torch.Tensor]:
        t = self.model.chain.forward(self.q.double())
        return t[:, :3, 3].float(), matrix_to_quat(t[:, :3, :3]).float()

    def _obs(self, tcp_p, tcp_q) -> dict:
        return {
            "agent": {"qpos": self.q.clone(), "qvel": self.dq * CONTROL_FREQ},
            "extra": {
                "joint_sin": torch.sin(self.q), "joint_cos": torch.cos(self.q),
                "prev_action": self.last_action.clone(),
                "keypoint_pose": torch.cat([self.key_pos, self.key_quat], -1),
                "tcp_pose": torch.cat([tcp_p, tcp_q], -1),
            },
        }

    def _info(self, tcp_p, tcp_q) -> dict:
        terms = reach_reward_terms(tcp_p, tcp_q, self.key_pos, self.key_quat, self.last_action, self.prev_action,
                                   self.dq * CONTROL_FREQ)
        success = (terms["dist"] <= self.success_pos_tol) & (terms["ori_err"] <= self.success_rot_tol)
        info = {"success": success, "position_error": terms["dist"], "orientation_error": terms["ori_err"],
                "elapsed_steps": self.elapsed.clone()}
        info.update({f"reward/{k}": v for k, v in terms.items()})
        return info

    # ------------------------------------------------------------------ the batched contract
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.generator.manual_seed(seed)
        idx = torch.as_tensor(options["env_idx"]) if options and "env_idx" in options else torch.arange(self.num_envs)
        self._reset_idx(idx, options)
        p, q = self.tcp_pose()
        return self._obs(p, q), self._info(p, q)

    def step(self, actions: torch.Tensor):
        a = torch.as_tensor(actions, dtype=torch.float32).clamp(-1, 1)
        self.prev_action = self.last_action
        self.last_action = a.clone()
        self.queue = torch.cat([a[:, None, : self.n], self.queue[:, :-1]], 1)
        applied = self.queue[torch.arange(self.num_envs), self.latency]
        dq = self.beta * applied * self.delta + self.rho * self.dq
        q_new = torch.minimum(torch.maximum(self.q + dq, self.lower), self.upper)
        self.dq = q_new - self.q
        self.q = q_new
        self.elapsed += 1
        p, q = self.tcp_pose()
        obs, info = self._obs(p, q), self._info(p, q)
        terms = {k.split("/", 1)[1]: v for k, v in info.items() if k.startswith("reward/")}
        reward = reach_reward(terms, self.reward_weights)
        terminated = info["success"].clone() if self.terminate_on_success else torch.zeros(self.num_envs, dtype=torch.bool)
        truncated = self.elapsed >= self.max_episode_steps
        done = terminated | truncated
        if done.any():
            final_obs, final_info = obs, info
            idx = torch.nonzero(done)[:, 0]
            self._reset_idx(idx)
            p, q = self.tcp_pose()
            obs, info = self._obs(p, q), self._info(p, q)
            info.update(final_observation=final_obs, final_info=final_info, _final_info=done, _final_observation=done)
        return obs, reward, terminated, truncated, info

    def close(self):
        pass

    def state_dict(self) -> dict:
        names = ("q", "dq", "beta", "rho", "key_pos", "key_quat", "last_action", "prev_action", "elapsed", "queue",
                 "latency")
        return {**{k: getattr(self, k).clone() for k in names}, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        for k, v in state.items():
            if k == "generator":
                self.generator.set_state(v)
            else:
                setattr(self, k, v.clone())
