"""Environment steps per second of our trainer against a plain loop of ManiSkill's own PPO
recipe, on the same env with the same number of CPU envs, in the same run.

The reference follows the facts of ManiSkill's ``examples/baselines/ppo/ppo.py`` (CleanRL-style):
separate actor and critic MLPs of three 256-unit Tanh layers on the flat state, log-std -0.5,
50 steps per rollout, 4 epochs, 32 minibatches, gamma 0.8, lambda 0.9, lr 3e-4, clip 0.2. It is
written here, not copied. Ours: the OnPolicyRunner with the paper's transformer (and the MLP
ablation) on the same ``CpuVectorEnv``. Steps per second count rollouts and updates together.

    python bench/trainer_throughput.py [--robot piper] [--num-envs 4] [--iterations 4]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np
import torch
import torch.nn as nn

from roboseek_ms.utils.io import save_atomic
from roboseek_ms.rl.vec_env import CpuVectorEnv


def flat_obs(obs) -> torch.Tensor:
    if isinstance(obs, dict):
        return torch.cat([flat_obs(v) for k, v in sorted(obs.items())], -1)
    return obs.float().reshape(obs.shape[0], -1)


class RecipeAgent(nn.Module):
    def __init__(self, obs_dim, act_dim):
        super().__init__()

        def mlp(out, std):
            layers = [nn.Linear(obs_dim, 256), nn.Tanh(), nn.Linear(256, 256), nn.Tanh(), nn.Linear(256, 256), nn.Tanh()]
            last = nn.Linear(256, out)
            nn.init.orthogonal_(last.weight, std)
            return nn.Sequential(*layers, last)

        self.critic, self.actor_mean = mlp(1, 1.0), mlp(act_dim, 0.01 * np.sqrt(2))
        self.actor_logstd = nn.Parameter(torch.full((1, act_dim), -0.5))


def recipe_steps_per_s(env: CpuVectorEnv, iterations: int, num_steps=50, epochs=4, minibatches=32,
                       gamma=0.8, lam=0.9) -> float:
    obs, _ = env.reset(seed=0)
    x = flat_obs(obs)
    act_dim = env.single_action_space.shape[0]
    agent = RecipeAgent(x.shape[1], act_dim)
    opt = torch.optim.Adam(agent.parameters(), lr=3e-4, eps=1e-5)
    N = env.num_envs
    t0 = time.perf_counter()
    for _ in range(iterations):
        xs, acts, logps, vals, rews, dones = [], [], [], [], [], []
        for _ in range(num_steps):
            with torch.no_grad():
                mean = agent.actor_mean(x)
                dist = torch.distributions.Normal(mean, agent.actor_logstd.exp().expand_as(mean))
                a = dist.sample()
                v = agent.critic(x)[:, 0]
            obs, r, term, trunc, info = env.step(a.clamp(-1, 1))
            xs.append(x), acts.append(a), logps.append(dist.log_prob(a).sum(-1)), vals.append(v)
            rews.append(r.float()), dones.append((term | trunc).float())
            x = flat_obs(obs)
        with torch.no_grad():
            nv = agent.critic(x)[:, 0]
        adv = torch.zeros(num_steps, N)
        last = torch.zeros(N)
        for t in reversed(range(num_steps)):
            nxt = nv if t == num_steps - 1 else vals[t + 1]
            delta = rews[t] + gamma * nxt * (1 - dones[t]) - vals[t]
            last = delta + gamma * lam * (1 - dones[t]) * last
            adv[t] = last
        X, A, LP = torch.cat(xs), torch.cat(acts), torch.cat(logps)
        ADV, RET = adv.reshape(-1), (adv + torch.stack(vals)).reshape(-1)
        mb = max(1, len(X) // minibatches)
        for _ in range(epochs):
            perm = torch.randperm(len(X))
            for i in range(0, len(X), mb):
                idx = perm[i:i + mb]
                mean = agent.actor_mean(X[idx])
                dist = torch.distributions.Normal(mean, agent.actor_logstd.exp().expand_as(mean))
                ratio = (dist.log_prob(A[idx]).sum(-1) - LP[idx]).exp()
                a_ = (ADV[idx] - ADV[idx].mean()) / (ADV[idx].std() + 1e-8)
                pg = torch.max(-a_ * ratio, -a_ * ratio.clamp(0.8, 1.2)).mean()
                vl = 0.5 * ((agent.critic(X[idx])[:, 0] - RET[idx]) ** 2).mean()
                opt.zero_grad()
                (pg + 0.5 * vl).backward()
                nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
                opt.step()
    return iterations * num_steps * N / (time.perf_counter() - t0)


def ours_steps_per_s(env: CpuVectorEnv, iterations: int, arch: str, robot_joints: int) -> float:
    from roboseek_ms.policy.actor_critic import ActuatorConfig
    from roboseek_ms.rl.curriculum import RewardCurriculum
    from roboseek_ms.rl.ppo import PPOConfig
    from roboseek_ms.rl.runner import OnPolicyRunner, RunnerConfig

    ppo = PPOConfig(num_steps=50, num_epochs=4, num_minibatches=2)
    runner = OnPolicyRunner(env, ActuatorConfig(robot_joints, arch=arch, embed_dim=48, ff_dim=96), ppo,
                            RewardCurriculum(), RunnerConfig(total_steps=iterations * 50 * env.num_envs,
                                                             log_dir="/tmp/roboseek-bench-ours", progress=False))
    t0 = time.perf_counter()
    runner.learn()
    return iterations * 50 * env.num_envs / (time.perf_counter() - t0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="piper")
    ap.add_argument("--num-envs", type=int, default=4)
    ap.add_argument("--num-workers", type=int, default=2)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--report", default=None)
    args = ap.parse_args(argv)
    joints = {"kinova_gen3": 7, "piper": 6}[args.robot]
    kw = dict(robot_uids=args.robot, obs_mode="state_dict", control_mode="pd_joint_delta_pos")
    res = {"recipe": [], "ours_transformer": [], "ours_mlp": []}
    with CpuVectorEnv("RoboSeek-Reach-v1", args.num_envs, num_workers=args.num_workers, env_kwargs=kw) as env:
        for _ in range(args.repeats):
            res["recipe"].append(recipe_steps_per_s(env, args.iterations))
            res["ours_transformer"].append(ours_steps_per_s(env, args.iterations, "transformer", joints))
            res["ours_mlp"].append(ours_steps_per_s(env, args.iterations, "mlp", joints))
    med = {k: statistics.median(v) for k, v in res.items()}
    print(f"RoboSeek-Reach-v1 / {args.robot}, {args.num_envs} physx_cpu envs in {args.num_workers} processes")
    print(f"{'trainer':28s} {'steps/s (median)':>17s} {'ratio':>7s}")
    for k in ("recipe", "ours_transformer", "ours_mlp"):
        print(f"{k:28s} {med[k]:17.0f} {med[k] / med['recipe']:7.2f}")
    if args.report:
        save_atomic({"config": vars(args), "runs": res, "median": med, "cpus": os.cpu_count()}, args.report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
