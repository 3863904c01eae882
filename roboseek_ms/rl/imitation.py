"""A faster path to a working actuator on 2 CPU cores: DAgger from an IK expert on the twin.

The paper trains the actuator with PPO alone, on a GPU. Here a transformer PPO update runs at
about a thousand samples a second, too slow for the tens of millions of steps precise reaching
takes, so ``roboseek train --pretrain-steps N`` first imitates a scripted expert (damped
least-squares IK to the keypoint, then joint steps towards the solution) on the kinematic twin,
with DAgger (the learner drives, the expert labels every visited state), and PPO then fine-tunes
the result in ManiSkill physics. Supervised labels carry far more signal per sample than returns.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from roboseek_ms.agents import agent_class
from roboseek_ms.agents.clear_ik import ClearIK
from roboseek_ms.agents.kinematics import homogeneous, solve_ik
from roboseek_ms.agents.model import robot_model
from roboseek_ms.policy.actor_critic import ActorCritic, actuator_inputs
from roboseek_ms.rl.device import DeviceEnv
from roboseek_ms.tasks.reach_twin import KinematicReachEnv
from roboseek_ms.utils.geometry import quat_to_matrix


@dataclass(frozen=True)
class ImitationConfig:
    steps: int
    """Environment steps of DAgger on the twin."""
    rollout_steps: int = 16
    lr: float = 1e-3
    batch_size: int = 2048
    updates_per_rollout: int = 4
    buffer_size: int = 262_144
    expert_mix_until: float = 0.3
    """Fraction of training over which the chance of executing the expert's action falls 1 -> 0."""
    exploration_std: float = 0.05
    ik_tol_m: float = 2e-3
    ik_tol_rad: float = 2e-2
    replan_every: int = 0
    """Re-solve the expert's IK goal from the current joints every this many steps (0: once per
    episode). With goals solved once, from where each episode started, two episodes passing
    through the same state can be labelled towards different IK branches: the learner averages
    them and, near a joint limit, stalls (measured: 28.6 mm short, pushing into a limit)."""
    clear_expert: bool = False
    """The expert's IK goals keep the arm's joint-space path out of the table (:class:`ObsIKExpert`
    ``clear``), as the scripted reacher's in physics do."""
    eval_every: int = 5
    """Iterations between held-out evaluations (deterministic, 128 twin keypoints, 100 steps).
    Success counted over episodes as they end is biased towards quick episodes: not used."""

    def as_dict(self) -> dict:
        return asdict(self)


class ObsIKExpert:
    """Per-env IK goals, solved from the observation when an episode starts; actions towards them.
    Works on any env with the Reach observations (the twin, CPU or GPU vector envs). The IK runs
    on the CPU in double precision; goals and actions follow the observation's device."""

    def __init__(self, uid: str, num_envs: int, gain: float = 1.0, clear: bool = False):

        self.gain = float(gain)
        """Share of the joint error commanded per step (1: all of it; under actuation latency a
        delayed loop is stable only below ``execute.reachers.stable_gain``)."""
        self.model = robot_model(uid)
        self.n = self.model.chain.dof
        self.delta = torch.as_tensor(agent_class(uid).arm_delta_limit, dtype=torch.float32)
        self.q_goal = torch.zeros(num_envs, self.n)
        self.valid = torch.zeros(num_envs, dtype=torch.bool)
        self.clear = ClearIK(uid, torch.as_tensor(agent_class(uid).keyframes["rest"].qpos)) if clear else None
        """With ``clear``: goals whose joint-space path keeps the arm out of the table, as the
        scripted reacher's in physics (:mod:`roboseek_ms.agents.clear_ik`); the twin has no table, and
        a plain solve's path from the rest pose to a low side grasp runs the hand 5 cm under it."""

    def _follow(self, device: torch.device) -> None:
        if self.q_goal.device != device:
            self.q_goal, self.valid, self.delta = (t.to(device) for t in (self.q_goal, self.valid, self.delta))

    def replan(self, obs: dict, idx: torch.Tensor) -> None:
        if len(idx) == 0:
            return
        self._follow(obs["agent"]["qpos"].device)
        idx = torch.as_tensor(idx).cpu()
        kp = obs["extra"]["keypoint_pose"].cpu()[idx].double()
        q0 = obs["agent"]["qpos"].cpu()[idx, : self.n].double()
        goal = homogeneous(quat_to_matrix(kp[:, 3:7]), kp[:, :3])
        if self.clear is not None:
            q, pe, re = self.clear.solve(q0, kp[:, :3], kp[:, 3:7])
        else:
            q, pe, re = solve_ik(self.model.chain, goal, q0, self.model.lower, self.model.upper, iters=80)
        at = idx.to(self.q_goal.device)
        self.q_goal[at] = q.float().to(self.q_goal.device)
        self.valid[at] = ((pe < 2e-3) & (re < 2e-2)).to(self.q_goal.device)

    def action(self, obs: dict) -> torch.Tensor:
        q = obs["agent"]["qpos"][:, : self.n].float()
        self._follow(q.device)
        return (self.gain * (self.q_goal - q) / self.delta).clamp(-1, 1)


class TwinIKExpert(ObsIKExpert):
    """:class:`ObsIKExpert` reading the twin's state directly."""

    def __init__(self, env: KinematicReachEnv):
        super().__init__(env.uid, env.num_envs)
        self.env = env

    def _obs(self):
        e = self.env
        return {"agent": {"qpos": e.q}, "extra": {"keypoint_pose": torch.cat([e.key_pos, e.key_quat], -1)}}

    def replan(self, idx: torch.Tensor, obs: dict | None = None) -> None:  # noqa: D102
        super().replan(obs if obs is not None else self._obs(), idx)

    def action(self, obs: dict | None = None) -> torch.Tensor:
        return super().action(obs if obs is not None else self._obs())


def pretrain_from_ik(policy: ActorCritic, env, cfg: ImitationConfig, progress: bool = True,
                     generator: torch.Generator | None = None, uid: str | None = None, seed: int | None = None,
                     evaluate: bool = True, on_iteration=None) -> list[dict]:
    """DAgger on ``env``: the twin, or any batched Reach env (then give ``uid``).
    ``on_iteration(row)`` is called with each iteration's history row (snapshots)."""
    from tqdm.auto import tqdm


    g = generator or torch.Generator().manual_seed(0)  # a CPU generator: draws are moved to `device`
    uid = uid or env.uid
    n = policy.cfg.num_joints
    device = next(policy.parameters()).device
    gain = getattr(env, "expert_gain", 1.0)
    env = DeviceEnv(env, device)
    expert = ObsIKExpert(uid, env.num_envs, gain=gain, clear=cfg.clear_expert)
    obs, _ = env.reset(seed=seed) if seed is not None else env.reset()
    expert.replan(obs, torch.arange(env.num_envs))
    space = getattr(env, "attention_space", None)
    # the actor and its encoder learn; the critic is left to PPO
    params = [p for name, p in policy.named_parameters() if not name.startswith("critic") and name != "log_std"]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    buf_inputs: dict[str, torch.Tensor] = {}
    buf_actions = torch.zeros(0, n, device=device)
    history: list[dict] = []
    iters = max(1, cfg.steps // (cfg.rollout_steps * env.num_envs))
    bar = tqdm(range(iters), disable=not progress, desc="imitation", unit="it")
    import time

    t0 = time.perf_counter()
    steps_done = 0
    for it in bar:
        mix = max(0.0, 1.0 - it / max(1.0, cfg.expert_mix_until * iters))
        new_inputs, new_actions = [], []
        for _ in range(cfg.rollout_steps):
            inputs = actuator_inputs(obs, n)
            a_exp = expert.action(obs)
            keep = expert.valid.clone()
            with torch.no_grad():
                a_pol = policy(inputs)[0]
            use_exp = (torch.rand(env.num_envs, generator=g) < mix).to(device)
            a = torch.where(use_exp[:, None], a_exp, a_pol)
            a = a + torch.randn(a.shape, generator=g).to(device) * cfg.exploration_std
            new_inputs.append({k: v[keep] for k, v in inputs.items()})
            new_actions.append(a_exp[keep])
            obs, _, term, trunc, info = env.step(torch.cat([a.clamp(-1, 1), torch.ones(env.num_envs, 1, device=device)], -1))
            steps_done += 1
            if cfg.replan_every and steps_done % cfg.replan_every == 0:
                expert.replan(obs, torch.arange(env.num_envs))
            elif "final_info" in info:
                expert.replan(obs, torch.nonzero(info["_final_info"].bool())[:, 0])
        step_inputs = {k: torch.cat([d[k] for d in new_inputs]) for k in new_inputs[0]}
        buf_inputs = {k: torch.cat([buf_inputs.get(k, v[:0]), v])[-cfg.buffer_size:] for k, v in step_inputs.items()}
        buf_actions = torch.cat([buf_actions, torch.cat(new_actions)])[-cfg.buffer_size:]
        policy.train()
        losses = []
        for _ in range(cfg.updates_per_rollout):
            idx = torch.randint(len(buf_actions), (min(cfg.batch_size, len(buf_actions)),), generator=g).to(device)
            mean = policy({k: v[idx] for k, v in buf_inputs.items()}, noise=True)[0]
            loss = ((mean - buf_actions[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            losses.append(loss.item())
        policy.eval()
        sr = float("nan")
        if evaluate and ((it + 1) % cfg.eval_every == 0 or it == iters - 1):
            sr = held_out_success(policy, uid, space)
        history.append({"iteration": it, "loss/imitation": sum(losses) / len(losses), "expert_mix": mix,
                        "eval/success_rate": sr, "buffer": len(buf_actions),
                        "env_steps": (it + 1) * cfg.rollout_steps * env.num_envs,
                        "wall_time_s": time.perf_counter() - t0})
        bar.set_postfix(loss=f"{history[-1]['loss/imitation']:.4f}", success=f"{sr:.2f}", mix=f"{mix:.2f}")
        if on_iteration is not None:
            on_iteration(history[-1])
    return history


@torch.no_grad()
def held_out_success(policy: ActorCritic, uid: str, attention_space, n: int = 128, steps: int = 100,
                     seed: int = 10_007) -> float:
    """Deterministic success (ends at success) on ``n`` held-out twin keypoints (the twin runs on
    the CPU; the policy wherever it lives)."""

    device = next(policy.parameters()).device
    env = DeviceEnv(KinematicReachEnv(uid, n, attention_space=attention_space, randomization=None, seed=seed,
                                      max_episode_steps=steps + 1), device)
    obs, _ = env.reset(seed=seed)
    ok = torch.zeros(n, dtype=torch.bool, device=device)
    alive = torch.ones(n, dtype=torch.bool, device=device)
    for _ in range(steps):
        a = policy(actuator_inputs(obs, env.n))[0]
        obs, _, term, trunc, info = env.step(torch.cat([a.clamp(-1, 1), torch.ones(n, 1, device=device)], -1))
        if "final_info" in info:
            ended = info["_final_info"] & alive
            ok |= ended & info["final_info"]["success"]
            alive &= ~info["_final_info"]
    return float(ok.float().mean())
