"""The ``roboseek`` command."""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import tyro

from roboseek_ms.utils.io import check_output_path, save_atomic
from roboseek_ms.utils.flags import PositiveInt


@dataclass(frozen=True)
class Render:
    """Record an episode offscreen (CPU renderer) into an mp4."""

    env: str = "RoboSeek-Reach-v1"
    """ManiSkill env id (``RoboSeek-Reach-v1`` or ``roboseek_ms:RoboSeek-Reach-v1``)."""
    robot: str = "kinova_gen3"
    """Robot uid: kinova_gen3 or piper."""
    out: Path = Path("videos/reach.mp4")
    """Where the mp4 goes."""
    policy: str = "ik"
    """actuator (a trained actuator: --checkpoint, else the packaged one), ik (scripted IK
    reacher), random or zero actions."""
    checkpoint: Path | None = None
    seed: int = 0
    episodes: PositiveInt = 1
    max_steps: PositiveInt = 60
    """Control steps per episode at 20 Hz."""


@dataclass(frozen=True)
class Demo:
    """The main job on its embedded default: videos of both robots reaching keypoints."""

    out_dir: Path = Path("videos")
    seed: int = 0
    episodes: PositiveInt = 3
    max_steps: PositiveInt = 40
    report: Path | None = None
    """Optional JSON report with the resolved config and each video's figures."""

    def __post_init__(self):
        check_output_path(self.report)


@dataclass(frozen=True)
class Check:
    """Check that SAPIEN finds a render device (and say what to install if not)."""


def run_render(cfg: Render) -> int:
    from roboseek_ms.eval.video import record_episode

    t = time.time()
    s = record_episode(cfg.env, cfg.robot, cfg.out, policy=cfg.policy, seed=cfg.seed,
                       max_steps=cfg.max_steps, episodes=cfg.episodes, checkpoint=cfg.checkpoint)
    print(f"wrote {s.out}: {s.frames} frames, {s.steps} steps, success={s.success}, "
          f"position error {s.position_error_m:.4f} m, orientation error {s.orientation_error_rad:.3f} rad "
          f"({time.time() - t:.1f} s)")
    return 0


def run_demo(cfg: Demo) -> int:
    from roboseek_ms.agents import ROBOT_UIDS
    from roboseek_ms.eval.video import record_episode
    from roboseek_ms.policy.checkpoint import PACKAGED_DIR

    results = []
    for uid in ROBOT_UIDS:
        # the scripted IK reacher, and the packaged learned actuator where there is one
        policies = ["ik"] + (["actuator"] if (PACKAGED_DIR / f"actuator_{uid}.pt").exists() else [])
        for policy in policies:
            out = cfg.out_dir / f"reach_{uid}_{policy}.mp4"
            t = time.time()
            s = record_episode("RoboSeek-Reach-v1", uid, out, policy=policy, seed=cfg.seed,
                               max_steps=cfg.max_steps, episodes=cfg.episodes)
            results.append({**asdict(s), "robot": uid, "policy": policy, "seconds": round(time.time() - t, 2)})
            print(f"{uid:12s} {policy:9s} {s.out}: {cfg.episodes} episodes, {s.frames} frames, "
                  f"last episode success={s.success} ({time.time() - t:.1f} s)")
    if cfg.report is not None:
        save_atomic({"command": "demo", "config": {k: str(v) for k, v in asdict(cfg).items()}, "videos": results},
                    cfg.report)
    return 0


def run_train(cfg) -> int:
    from roboseek_ms.rl.train import summary, train

    print(summary(train(cfg)))
    return 0


def run_eval_actuator(cfg) -> int:
    from roboseek_ms.eval.actuator import evaluate_actuator, summary

    report = evaluate_actuator(cfg)
    if cfg.report is not None:
        save_atomic(report, Path(cfg.report))
    print(summary(report))
    return 0


def run_package(cfg) -> int:
    from roboseek_ms.policy.package import package_actuator

    print(f"packaged {package_actuator(cfg)}")
    return 0


def run_cem(cfg) -> int:
    from roboseek_ms.loop.commands import run_cem_cmd, summary

    print(summary(run_cem_cmd(cfg)))
    return 0


def run_reward_gen(cfg) -> int:
    from roboseek_ms.loop.reward_gen import run_reward_gen as generate
    from roboseek_ms.loop.reward_gen import summary

    from roboseek_ms.rewardgen.llm import ModelError

    try:
        rep = generate(cfg)
    except ModelError as e:
        print(f"roboseek: error: {e}", file=sys.stderr)
        return 2
    print(summary(rep))
    return 0 if not rep["refused"] else 1


def run_eval(cfg) -> int:
    from roboseek_ms.eval.task import run_eval_cmd, summary

    print(summary(run_eval_cmd(cfg)))
    return 0


def run_benchmark(cfg, argv: list[str] | None = None) -> int:
    from roboseek_ms.eval.benchmark import run_benchmark as bench
    from roboseek_ms.eval.benchmark import summary

    print(summary(bench(cfg, argv=list(sys.argv[1:] if argv is None else argv))))
    return 0


def run_pipeline(cfg) -> int:
    from roboseek_ms.eval.pipeline import run_pipeline, summary

    print(summary(run_pipeline(cfg)))
    return 0


def run_replay(cfg) -> int:
    from roboseek_ms.eval.replay import run_replay as replay

    return replay(cfg)


def run_check(_: Check) -> int:
    from roboseek_ms.utils.render_device import render_device_problem

    problem = render_device_problem()
    if problem:
        print(problem, file=sys.stderr)
        return 1
    import sapien

    print(f"render device OK (SAPIEN {sapien.__version__})")
    return 0


def main(argv: list[str] | None = None) -> int:
    from roboseek_ms.eval.actuator import EvalActuatorConfig
    from roboseek_ms.eval.benchmark import BenchmarkCmd
    from roboseek_ms.eval.pipeline import PipelineCmd
    from roboseek_ms.eval.replay import ReplayCmd
    from roboseek_ms.eval.task import EvalCmd
    from roboseek_ms.loop.commands import CemCmd
    from roboseek_ms.loop.reward_gen import RewardGenCmd
    from roboseek_ms.policy.package import PackageActuator
    from roboseek_ms.reconstruct.commands import COMMANDS as REAL2SIM
    from roboseek_ms.rl.train import TrainConfig

    cmd = tyro.extras.subcommand_cli_from_dict(
        {
            **{name: c for name, (c, _) in REAL2SIM.items()},
            "render": Render,
            "demo": Demo,
            "check": Check,
            "train": TrainConfig,
            "eval-actuator": EvalActuatorConfig,
            "package-actuator": PackageActuator,
            "cem": CemCmd,
            "reward-gen": RewardGenCmd,
            "eval": EvalCmd,
            "pipeline": PipelineCmd,
            "replay": ReplayCmd,
            "benchmark": BenchmarkCmd,
        },
        args=argv,
        prog="roboseek",
        description="RoboSeek on ManiSkill3: tasks, actuator training, CEM, evaluation, videos.",
    )
    from roboseek_ms.eval.actuator import EvalActuatorConfig
    from roboseek_ms.rl.train import TrainConfig

    handlers = {Render: run_render, Demo: run_demo, Check: run_check, TrainConfig: run_train,
                EvalActuatorConfig: run_eval_actuator, PackageActuator: run_package,
                CemCmd: run_cem, RewardGenCmd: run_reward_gen, EvalCmd: run_eval, PipelineCmd: run_pipeline, ReplayCmd: run_replay,
                BenchmarkCmd: lambda c: run_benchmark(c, argv),
                **{c: run for c, run in REAL2SIM.values()}}
    try:
        return handlers[type(cmd)](cmd)
    except (ValueError, KeyError, FileNotFoundError, FileExistsError) as e:
        print(f"roboseek: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        from roboseek_ms.utils.render_device import RenderDeviceMissing

        if isinstance(e, RenderDeviceMissing):
            print(f"roboseek: {e}", file=sys.stderr)
            return 3
        raise


if __name__ == "__main__":
    sys.exit(main())
