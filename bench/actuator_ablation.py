"""Learning curves at equal steps: the transformer against the MLP, sin/cos against raw angles.

Each variant is trained the same way (DAgger from the IK expert on the kinematic twin, the path
``roboseek train --pretrain-steps`` takes) for the same number of environment steps; every few
iterations its deterministic success on 256 held-out twin keypoints is measured. Writes a PNG
and a JSON of the curves and prints the final figures.

    python bench/actuator_ablation.py [--robot piper] [--iterations 40] [--out bench_out/ablation.png]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

from roboseek_ms.policy.actor_critic import ActorCritic, ActuatorConfig, actuator_inputs
from roboseek_ms.rl.imitation import ImitationConfig, pretrain_from_ik
from roboseek_ms.rl.twin import KinematicReachEnv

VARIANTS = {  # all with the keypoint also in the TCP frame, as the packaged actuators, but the last
    "transformer, sin/cos": dict(arch="transformer", joint_encoding="trig", relative_keypoint=True),
    "transformer, raw angles": dict(arch="transformer", joint_encoding="raw", relative_keypoint=True),
    "MLP, sin/cos": dict(arch="mlp", joint_encoding="trig", relative_keypoint=True),
    "transformer, sin/cos, base-frame keypoint only": dict(arch="transformer", joint_encoding="trig",
                                                           relative_keypoint=False),
}


def held_out_success(policy, robot: str, n: int = 256) -> float:
    env = KinematicReachEnv(robot, n, randomization=None, seed=10_007, terminate_on_success=False)
    obs, info = env.reset(seed=10_007)
    for _ in range(100):
        with torch.no_grad():
            a = policy.act(actuator_inputs(obs, env.n), deterministic=True)[0]
        obs, _, _, _, info = env.step(torch.cat([a, torch.ones(n, 1)], -1))
    return float(info["success"].float().mean())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="piper")
    ap.add_argument("--iterations", type=int, default=40)
    ap.add_argument("--num-envs", type=int, default=128)
    ap.add_argument("--eval-every", type=int, default=5)
    ap.add_argument("--out", default="bench_out/actuator_ablation.png")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_joints = {"kinova_gen3": 7, "piper": 6}[args.robot]
    curves = {}
    for name in args.variants:
        kw = VARIANTS[name]
        torch.manual_seed(0)
        policy = ActorCritic(ActuatorConfig(n_joints, embed_dim=48, ff_dim=96, **kw))
        points = [(0, 0.0, held_out_success(policy, args.robot))]
        env = KinematicReachEnv(args.robot, args.num_envs, seed=1)
        t0 = time.time()
        chunk = args.eval_every
        for done in range(chunk, args.iterations + 1, chunk):
            pretrain_from_ik(policy, env, ImitationConfig(steps=chunk * 16 * args.num_envs, expert_mix_until=0.0,
                                                          updates_per_rollout=32, batch_size=1024, lr=5e-4),
                             progress=False, generator=torch.Generator().manual_seed(done))
            points.append((done * 16 * args.num_envs, time.time() - t0, held_out_success(policy, args.robot)))
            print(f"{name:26s} steps {points[-1][0]:8d}  {points[-1][1]:6.0f} s  success {points[-1][2]:.3f}", flush=True)
        curves[name] = points
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, pts in curves.items():
        ax.plot([p[0] for p in pts], [p[2] for p in pts], marker="o", label=name)
    ax.set_xlabel("environment steps (kinematic twin, DAgger from the IK expert)")
    ax.set_ylabel("held-out success (1 cm / 0.1 rad)")
    ax.set_title(f"Actuator ablations, {args.robot}")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = out.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    os.replace(tmp, out)
    out.with_suffix(".json").write_text(json.dumps(curves, indent=1))
    print(f"wrote {out}")
    ref = curves.get("transformer, sin/cos")
    for name, pts in curves.items():
        ratio = f", {pts[-1][2] / max(ref[-1][2], 1e-9):.2f} x the transformer with sin/cos" if ref else ""
        print(f"{name:26s} final success {pts[-1][2]:.3f} after {pts[-1][0]} steps ({pts[-1][1]:.0f} s){ratio}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
