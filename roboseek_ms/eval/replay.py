"""``roboseek replay``: ManiSkill's trajectory replay (``mani_skill.trajectory.replay_trajectory``)
for trajectories of this project's envs.

ManiSkill's tool reads the env id from the trajectory's JSON and makes the env by that id, but it
imports only ManiSkill's own tasks, so ``RoboSeek-*-v1`` are unknown to it. This command imports
``roboseek_ms`` first (registering the ids and the guard that refuses asset-download prompts) and
then runs the tool's ``main`` in the same process with the same options. With ``--num-envs`` > 1
on a CPU backend the tool replays in a process pool; its workers are started so that they import
``roboseek_ms`` too.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Annotated, Optional

import tyro

import roboseek_ms  # noqa: F401  (registers the envs and the no-prompt guard before ManiSkill's tool loads)


@dataclass(frozen=True)
class ReplayCmd:
    """Replay a ManiSkill trajectory (.h5 with its .json beside it) of a RoboSeek env, by actions or
    by env states, optionally into another observation or control mode; ManiSkill's
    replay_trajectory with the project's envs registered."""

    traj_path: Path
    """Trajectory .h5 file (RecordEpisode's output; the .json of the same name must be beside it)."""
    sim_backend: Annotated[Optional[str], tyro.conf.arg(aliases=["-b"])] = None
    """physx_cpu or physx_cuda; default: the backend the trajectory was recorded with."""
    obs_mode: Annotated[Optional[str], tyro.conf.arg(aliases=["-o"])] = None
    """Observation mode of the replayed trajectory (default: the recorded one)."""
    target_control_mode: Annotated[Optional[str], tyro.conf.arg(aliases=["-c"])] = None
    """Convert the actions to this control mode (only from pd_joint_pos or pd_joint_delta_pos; not
    with --use-env-states)."""
    verbose: bool = False
    """Print more while replaying."""
    save_traj: bool = False
    """Write the replayed trajectory beside the input as <name>.<obs_mode>.<control_mode>.<backend>.h5
    (the input is never overwritten)."""
    save_video: bool = False
    """Write videos of the replay (needs a render device)."""
    max_retry: int = 0
    """Tries per trajectory until it ends in success."""
    discard_timeout: bool = False
    """Drop episodes that end truncated by the time limit."""
    allow_failure: bool = False
    """Keep episodes that do not end in success in the saved trajectory and videos (without it
    they are dropped)."""
    vis: bool = False
    """Show the replay in SAPIEN's viewer (needs a display)."""
    use_env_states: bool = False
    """Replay by the recorded env states (set after every step) instead of by actions alone: the
    replay then matches the recording at every step."""
    use_first_env_state: bool = False
    """Set only the first recorded env state, then replay by actions."""
    count: Optional[int] = None
    """Number of trajectories to replay (default: all)."""
    reward_mode: Optional[str] = None
    """Reward mode of the replay env (default: the env's first: dense for RoboSeek-Reach-v1)."""
    record_rewards: bool = False
    """Store rewards in the replayed trajectory."""
    shader: Optional[str] = None
    """Shader for all cameras (e.g. rt); default: the recorded one."""
    video_fps: Optional[int] = None
    """Frame rate of the videos (default: the control frequency)."""
    render_mode: str = "rgb_array"
    """Render mode of the videos (rgb_array, sensors or all)."""
    num_envs: Annotated[int, tyro.conf.arg(aliases=["-n"])] = 1
    """Parallel envs: worker processes on a CPU backend, sub-scenes on the GPU one."""

    def __post_init__(self):
        path = Path(self.traj_path)
        if path.suffix != ".h5":
            raise ValueError(f"--traj-path must name a .h5 trajectory, got {str(path)!r}")
        if not path.is_file():
            raise ValueError(f"--traj-path: no trajectory at {path}")
        if not path.with_suffix(".json").is_file():
            raise ValueError(f"--traj-path: {path.with_suffix('.json')} (the trajectory's metadata) is missing")
        if self.num_envs < 1:
            raise ValueError(f"--num-envs must be >= 1, got {self.num_envs}")
        if self.count is not None and self.count < 1:
            raise ValueError(f"--count must be >= 1, got {self.count}")


def maniskill_args(cmd: ReplayCmd):
    """ManiSkill's ``replay_trajectory.Args`` with this command's options (an option of a newer
    ManiSkill that this command does not know keeps its default)."""
    from mani_skill.trajectory.replay_trajectory import Args

    known = {f.name for f in fields(Args)}
    values = {f.name: getattr(cmd, f.name) for f in fields(ReplayCmd) if f.name in known}
    values["traj_path"] = str(cmd.traj_path)
    return Args(**values)


def _main_helper(x):
    """The pool workers' entry: unpickled by name from this module, so a spawned worker imports
    ``roboseek_ms`` (and registers the envs) before ManiSkill's ``_main`` makes its env."""
    from mani_skill.trajectory import replay_trajectory

    return replay_trajectory._main(*x)


@contextlib.contextmanager
def _pool_workers_import_roboseek():
    from mani_skill.trajectory import replay_trajectory

    helper, method = replay_trajectory._main_helper, mp.get_start_method(allow_none=True)
    replay_trajectory._main_helper = _main_helper
    # spawn, as ManiSkill's script sets it ("due to warp init issue"): no forked copy of this
    # process's simulator in the workers
    mp.set_start_method("spawn", force=True)
    try:
        yield
    finally:
        replay_trajectory._main_helper = helper
        mp.set_start_method(method, force=True)


def run_replay(cmd: ReplayCmd) -> int:
    from mani_skill.trajectory import replay_trajectory

    args = maniskill_args(cmd)
    with _pool_workers_import_roboseek():
        replay_trajectory.main(args)
    return 0
