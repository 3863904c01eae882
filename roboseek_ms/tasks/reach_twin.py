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
from roboseek_ms.utils.geometry import matrix_to_quat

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


class KinematicReachEnv:
    """``num_envs`` Reach episodes of robot ``uid`` in torch (CPU)."""

    def __init__(self, uid: str, num_envs: int, attention_space: AttentionSpace | dict | None = None,
                 max_episode_steps: int = 100, success_pos_tol: float = 0.01, success_rot_tol: float = 0.1,
                 robot_init_qpos_noise: float = 0.02, randomization: TwinRandomization | None = TwinRandomization(),
                 terminate_on_success: bool = True, seed: int = 0):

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

    # ------------------------------------------------------------------ helpers
    def _rand(self, *shape):
        return torch.rand(*shape, generator=self.generator)

    def _reset_idx(self, idx: torch.Tensor, options: dict | None = None):
        b = len(idx)
        if b == 0:
            return
        self.q[idx] = self.rest + torch.randn(b, self.n, generator=self.generator) * self.noise
        r = self.randomization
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
        dq = self.beta * a[:, : self.n] * self.delta + self.rho * self.dq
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
        names = ("q", "dq", "beta", "rho", "key_pos", "key_quat", "last_action", "prev_action", "elapsed")
        return {**{k: getattr(self, k).clone() for k in names}, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        for k, v in state.items():
            if k == "generator":
                self.generator.set_state(v)
            else:
                setattr(self, k, v.clone())
