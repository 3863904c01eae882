"""CEM's rollouts of one iteration run together, spread over processes.

The CPU simulator holds one env per process (``physx_cpu``), so the candidates of an iteration
run together the way gymnasium's AsyncVectorEnv runs envs: each worker process builds the same
task env and reacher, is sent this process's snapshot of the step's start state (it resets with
the same seed, then restores it), and rolls out its share of the candidates while this process
rolls out the rest. A worker whose state then differs from this process's is an error, not a
silent bias. Candidate ``i`` of the whole run gets its own qpos-noise stream (``seed``, ``i``),
wherever it runs; a return still differs slightly with what its env simulated before (PhysX
keeps solver caches outside the state dict that a snapshot restores: measured 3e-5 in a
grasp_handle return). Workers do not re-run the earlier steps themselves: after a grasp two
processes' physics had drifted far apart.

With ``workers=0`` everything runs in this process, one rollout after another.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import torch

from roboseek_ms.cem.objective import StepStart, restore_step_start, rollout_candidates
from roboseek_ms.execute.reachers import load_reacher
from roboseek_ms.execute.robot import robot_view
from roboseek_ms.rewardgen.reward_file import use_reward_file
from roboseek_ms.tasks.registry import make_task_env


def auto_workers(requested: int, rollouts_per_iteration: int) -> int:
    """``requested`` >= 0 as given; -1: one worker per spare core, at most 3 (each holds a
    simulator, about 0.7 GB), and no more than there are rollouts to share."""
    if requested >= 0:
        return requested
    spare = max(0, (os.cpu_count() or 1) - 1)
    return max(0, min(3, spare, rollouts_per_iteration - 1))


@dataclass
class EnvSpec:
    """What a worker needs to build the same env and reacher as this process."""

    env: str
    robot: str
    world: str = "sim"
    packages_dir: Path | None = None
    reacher: str = "ik"
    checkpoint: Path | None = None
    extra_spaces: list = field(default_factory=list)
    domain_randomization: bool = False
    rewards: Path | None = None
    """A reward file (:mod:`roboseek_ms.rewardgen.reward_file`) the worker's env uses, as this
    process's does; None: the hand-written rewards."""
    step_checkpoints: dict = field(default_factory=dict)
    """{step: checkpoint} of the actuators trained per step (:mod:`roboseek_ms.loop.actuator_steps`)."""


def state_fingerprint(env) -> torch.Tensor:
    """Every tensor of the env's state dict, flattened into one vector (the start-state check)."""
    parts = []

    def walk(d):
        for k in sorted(d):
            v = d[k]
            if isinstance(v, dict):
                walk(v)
            elif isinstance(v, torch.Tensor):
                parts.append(v.detach().cpu().double().reshape(-1))

    walk(env.unwrapped.get_state_dict())
    return torch.cat(parts) if parts else torch.zeros(0, dtype=torch.float64)


def _serve(conn, spec: EnvSpec) -> None:
    torch.set_num_threads(1)
    env = make_task_env(spec.env, spec.robot, spec.world, spec.packages_dir,
                        domain_randomization=spec.domain_randomization or None)
    try:
        use_reward_file(env, spec.rewards)
        reacher = load_reacher(robot_view(env).facts, spec.reacher, spec.checkpoint, spec.extra_spaces,
                               step_checkpoints=spec.step_checkpoints)
        conn.send(("ok", None))
        start = None
        while True:
            msg = conn.recv()
            try:
                if msg[0] == "close":
                    return
                if msg[0] == "prepare":
                    start = msg[1]
                    restore_step_start(env, start)
                    conn.send(("ok", state_fingerprint(env)))
                elif msg[0] == "rollout":
                    _, rows, ids, qpos_noise, seed = msg
                    conn.send(("ok", rollout_candidates(env, start, reacher, rows, ids, qpos_noise, seed)))
            except Exception:  # reported to the parent, which raises it
                conn.send(("error", traceback.format_exc()))
    finally:
        env.close()


class RolloutPool:
    """Worker processes for :func:`roboseek_ms.cem.refine.refine_step`'s rollouts (module docstring).
    Use as a context manager, or call :meth:`close`."""

    def __init__(self, spec: EnvSpec, workers: int):
        if workers < 0:
            raise ValueError(f"rollout workers must be >= 0, got {workers}")
        self.spec = spec
        self.conns, self.procs = [], []
        ctx = mp.get_context("spawn")
        try:
            for i in range(workers):
                parent, child = ctx.Pipe()
                p = ctx.Process(target=_serve, args=(child, spec), daemon=True, name=f"cem-rollouts-{i}")
                p.start()
                child.close()
                self.conns.append(parent)
                self.procs.append(p)
            for i in range(workers):
                self._recv(i)
        except BaseException:
            self.close()
            raise

    @property
    def workers(self) -> int:
        return len(self.conns)

    def _recv(self, i: int):
        try:
            status, payload = self.conns[i].recv()
        except EOFError:
            raise RuntimeError(f"CEM rollout worker {i} died (exit code {self.procs[i].exitcode})") from None
        if status == "error":
            raise RuntimeError(f"CEM rollout worker {i} failed:\n{payload}")
        return payload

    def prepare(self, start: StepStart, fingerprint: torch.Tensor, atol: float = 1e-5) -> None:
        """Every worker takes ``start`` as its step's start state; each must then match
        ``fingerprint`` (:func:`state_fingerprint` of this process's env)."""
        step_name, seed = start.step_name, start.seed
        for c in self.conns:
            c.send(("prepare", start))
        for i in range(self.workers):
            theirs = self._recv(i)
            same_shape = theirs.shape == fingerprint.shape and theirs.numel() > 0
            diff = float((theirs - fingerprint).abs().max()) if same_shape else float("inf")
            if diff > atol:
                raise RuntimeError(f"CEM rollout worker {i} reached another start state for step {step_name!r} "
                                   f"(seed {seed}): max state difference {diff:.3g} > {atol}")

    def map(self, local, rows: torch.Tensor, ids: list[int], qpos_noise: float, seed: int) -> list[tuple]:
        """Rows [B, 3] spread over the workers and ``local`` (this process's share, a callable
        ``(rows, ids) -> results``), in order."""
        shares = self.workers + 1
        per = -(-len(rows) // shares)
        chunks = [(rows[i * per:(i + 1) * per], ids[i * per:(i + 1) * per]) for i in range(shares)]
        sent = []
        for i, (r, d) in enumerate(chunks[1:]):
            if len(d):
                self.conns[i].send(("rollout", r, d, qpos_noise, seed))
                sent.append(i)
        out = local(*chunks[0]) if len(chunks[0][1]) else []
        for i in sent:
            out += self._recv(i)
        return out

    def close(self) -> None:
        for c in self.conns:
            try:
                c.send(("close",))
            except (OSError, BrokenPipeError):
                pass
        for p in self.procs:
            p.join(timeout=30)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)
        for c in self.conns:
            c.close()
        self.conns, self.procs = [], []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
