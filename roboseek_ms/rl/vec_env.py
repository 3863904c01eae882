"""Batched environments for PPO: a multi-process ``physx_cpu`` vector env with the same
batched-tensor contract as ManiSkill's GPU
:class:`~mani_skill.vector.wrappers.gymnasium.ManiSkillVectorEnv`, and :func:`make_batched_env`,
which picks one of the two.

Each worker process holds a few single-env (``num_envs=1``) ``physx_cpu`` ManiSkill envs and steps
them one after the other; the parent sends every worker its slice of the actions and waits for all,
then concatenates the results leaf by leaf. Data cross the process boundary as numpy arrays (torch
tensors are unboxed into numpy in the worker and boxed again in the parent), so no shared-memory
file descriptors pile up.

Randomness: ManiSkill draws the initial state of an *unseeded* reset (the auto-resets) from the
process-global torch RNG. Each env here therefore keeps its own torch and numpy global RNG state,
swapped in around every call into that env and re-derived from the seed on every seeded reset, so
envs in different worker processes do not repeat each other's episodes and a run under a seed gives
the same numbers whatever ``num_workers`` is.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import traceback
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector.utils import batch_space

__all__ = ["CpuVectorEnv", "make_batched_env", "registered_max_episode_steps"]

VALID_SIM_BACKENDS = ("auto", "cpu", "gpu")
_CPU_ALIASES = ("cpu", "physx_cpu")
_GPU_ALIASES = ("gpu", "physx_cuda", "cuda")


# ----------------------------------------------------------------------------- wire format
class _Packed:
    """A torch tensor on the wire: its numpy array (the parent turns it back into a tensor)."""

    __slots__ = ("array",)

    def __init__(self, array: np.ndarray):
        self.array = array

    def __reduce__(self):
        return (_Packed, (self.array,))


_MISSING = object()


def _encode(x: Any, batch_row: bool = False) -> Any:
    """Tensors -> _Packed(numpy copy); dicts/lists/tuples recursively; anything else as is.
    ``batch_row``: make 0-d tensors/arrays 1-d (a row of a batch)."""
    if isinstance(x, torch.Tensor):
        t = x.detach().cpu()
        if batch_row and t.ndim == 0:
            t = t.reshape(1)
        try:
            return _Packed(t.clone().numpy())
        except TypeError:  # dtypes numpy lacks (bfloat16, ...): let torch pickle it
            return t.clone()
    if isinstance(x, np.ndarray):
        return x.reshape(1) if batch_row and x.ndim == 0 else x.copy()
    if isinstance(x, dict):
        return {k: _encode(v, batch_row) for k, v in x.items()}
    if isinstance(x, (list, tuple)) and not batch_row:
        return type(x)(_encode(v) for v in x)
    return x


def _decode(x: Any) -> Any:
    if isinstance(x, _Packed):
        return torch.from_numpy(x.array)
    if isinstance(x, dict):
        return {k: _decode(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_decode(v) for v in x)
    return x


def _is_arrayish(x: Any) -> bool:
    return isinstance(x, (_Packed, np.ndarray, torch.Tensor))


def _merge(parts: list) -> Any:
    """Concatenate per-env (or per-worker) trees leaf by leaf along dim 0.

    Array leaves are concatenated (an array key missing from some parts is dropped); plain values
    (python bools, numbers, strings) are kept when all parts agree, bools that disagree become
    ``any(...)``, anything else that disagrees is dropped."""
    if all(isinstance(p, dict) for p in parts):
        out = {}
        for k in dict.fromkeys(k for p in parts for k in p):
            vals = [p[k] for p in parts if k in p]
            structured = any(_is_arrayish(v) or isinstance(v, dict) for v in vals)
            if structured and len(vals) != len(parts):
                continue
            m = _merge(vals)
            if m is not _MISSING:
                out[k] = m
        return out
    if all(isinstance(p, _Packed) for p in parts):
        try:
            return _Packed(np.concatenate([p.array for p in parts], axis=0))
        except ValueError:
            return _MISSING
    if all(isinstance(p, np.ndarray) for p in parts):
        try:
            return np.concatenate(parts, axis=0)
        except ValueError:
            return _MISSING
    if all(isinstance(p, torch.Tensor) for p in parts):
        try:
            return torch.cat(parts, dim=0)
        except RuntimeError:
            return _MISSING
    if any(_is_arrayish(p) or isinstance(p, dict) for p in parts):
        return _MISSING
    first = parts[0]
    try:
        agree = all(bool(p == first) for p in parts)
    except Exception:  # noqa: BLE001  (comparison of exotic values)
        agree = False
    if agree:
        return first
    if all(isinstance(p, (bool, np.bool_)) for p in parts):
        return any(bool(p) for p in parts)
    return _MISSING


def _split_options(options: dict, n: int) -> list[dict]:
    """Per-env option dicts: tensors/arrays whose leading dim is ``n`` are split row by row (row k
    to the k-th env being reset, shape [1, ...]); nested dicts recursively; other values go to
    all."""

    def split(v: Any) -> list:
        if isinstance(v, dict):
            rows: list[dict] = [{} for _ in range(n)]
            for key, val in v.items():
                for row, item in zip(rows, split(val)):
                    row[key] = item
            return rows
        if isinstance(v, (torch.Tensor, np.ndarray)) and v.ndim >= 1 and v.shape[0] == n:
            return [v[k : k + 1] for k in range(n)]
        return [v] * n

    return split({k: v for k, v in options.items() if k != "env_idx"})


def _derive_seed(seed: int) -> int:
    """The seed of an env's own global-RNG stream after a reset with ``seed`` (distinct from
    ``seed`` itself, which ManiSkill uses for the seeded episode)."""
    return int(
        np.random.SeedSequence([int(seed) % 2**64, 0x726F626F]).generate_state(1, np.uint64)[0] >> 1
    )


def registered_max_episode_steps(env_id: str) -> int | None:
    """``max_episode_steps`` of ``env_id`` from ManiSkill's registry (else gymnasium's spec)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    spec = REGISTERED_ENVS.get(env_id)
    if spec is not None and spec.max_episode_steps is not None:
        return int(spec.max_episode_steps)
    try:
        steps = gym.spec(env_id).max_episode_steps
    except gym.error.Error:
        return None
    return None if steps is None else int(steps)


# ----------------------------------------------------------------------------- worker
class _Slot:
    """One env in a worker with its own global RNG states."""

    def __init__(self, env: gym.Env, seed: int):
        self.env = env
        self.last_obs: Any = None
        self.last_info: Any = None
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        d = _derive_seed(seed)
        self.torch_rng = torch.Generator().manual_seed(d).get_state()
        self.np_rng = np.random.RandomState(d % 2**32).get_state()

    def run(self, fn, *args, **kwargs):
        torch.set_rng_state(self.torch_rng)
        np.random.set_state(self.np_rng)
        try:
            return fn(*args, **kwargs)
        finally:
            self.torch_rng = torch.get_rng_state()
            self.np_rng = np.random.get_state()


def _flags(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=bool).reshape(-1)


def _worker(conn, env_id: str, env_kwargs: dict, global_indices: list[int], seed: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and closes us
    torch.set_num_threads(1)
    parent = mp.parent_process()
    slots: list[_Slot] = []

    def reply(msg) -> None:
        try:
            conn.send(msg)
        except (BrokenPipeError, EOFError, ConnectionResetError):
            raise
        except Exception:  # noqa: BLE001  (e.g. an unpicklable result)
            conn.send(("error", traceback.format_exc()))

    try:
        try:
            import roboseek_ms  # noqa: F401  (registers the envs)

            for g in global_indices:
                env = gym.make(env_id, num_envs=1, sim_backend="physx_cpu", **env_kwargs)
                slots.append(_Slot(env, seed + g))
            base = slots[0].env.unwrapped
            spaces = {
                "single_action_space": base.single_action_space,
                "single_observation_space": base.single_observation_space,
            }
            reply(("ok", spaces))
        except Exception:  # noqa: BLE001
            reply(("error", traceback.format_exc()))
            return

        while True:
            if not conn.poll(1.0):
                if parent is not None and not parent.is_alive():
                    return
                continue
            try:
                cmd, data = conn.recv()
            except (EOFError, OSError):
                return
            if cmd == "close":
                reply(("ok", None))
                return
            try:
                if cmd == "step":
                    result = _worker_step(slots, *data)
                elif cmd == "reset":
                    result = _worker_reset(slots, data)
                elif cmd == "call":
                    result = _worker_call(slots, *data)
                else:
                    raise ValueError(f"unknown command {cmd!r}")
                reply(("ok", result))
            except (BrokenPipeError, EOFError, ConnectionResetError):
                return
            except Exception:  # noqa: BLE001
                reply(("error", traceback.format_exc()))
    finally:
        for s in slots:
            with contextlib.suppress(Exception):
                s.env.close()
        with contextlib.suppress(OSError):
            conn.close()


def _worker_reset(slots: list[_Slot], jobs: list[tuple[int, int | None, dict]]) -> tuple:
    for j, seed, options in jobs:
        slot = slots[j]
        if seed is not None:
            slot.reseed(seed)
        obs, info = slot.run(slot.env.reset, seed=seed, options=_decode(options))
        slot.last_obs, slot.last_info = _encode(obs, True), _encode(info, True)
    return _merge([s.last_obs for s in slots]), _merge([s.last_info for s in slots])


def _worker_step(slots: list[_Slot], actions: np.ndarray, ignore_terminations: bool) -> dict:
    k = len(slots)
    reward = np.zeros(k, np.float32)
    term = np.zeros(k, bool)
    trunc = np.zeros(k, bool)
    final_obs, final_info = [], []
    for j, slot in enumerate(slots):
        obs, r, te, tr, info = slot.run(slot.env.step, torch.from_numpy(actions[j : j + 1].copy()))
        reward[j] = float(
            np.asarray(r.detach().cpu() if isinstance(r, torch.Tensor) else r).reshape(-1)[0]
        )
        term[j] = False if ignore_terminations else bool(_flags(te)[0])
        trunc[j] = bool(_flags(tr)[0])
        obs, info = _encode(obs, True), _encode(info, True)
        final_obs.append(obs)
        final_info.append(info)
        if term[j] or trunc[j]:
            obs, info = slot.run(slot.env.reset)
            obs, info = _encode(obs, True), _encode(info, True)
        slot.last_obs, slot.last_info = obs, info
    done = term | trunc
    out = {
        "obs": _merge([s.last_obs for s in slots]),
        "info": _merge([s.last_info for s in slots]),
        "reward": reward,
        "terminated": term,
        "truncated": trunc,
        "final_obs": None,
        "final_info": None,
    }
    if done.any():
        out["final_obs"], out["final_info"] = _merge(final_obs), _merge(final_info)
    return out


def _worker_call(slots: list[_Slot], name: str, args: tuple, kwargs: dict) -> list:
    results = []
    for slot in slots:
        base = slot.env.unwrapped
        attr = getattr(base, name)
        if callable(attr):
            results.append(_encode(slot.run(attr, *_decode(args), **_decode(kwargs))))
        elif args or kwargs:
            raise TypeError(f"{type(base).__name__}.{name} is not callable but got arguments")
        else:
            results.append(_encode(attr))
    return results


# ----------------------------------------------------------------------------- parent
class CpuVectorEnv:
    """``num_envs`` single-env ``physx_cpu`` ManiSkill envs in ``num_workers`` spawned processes,
    behind the batched-tensor contract of ManiSkill's GPU ``ManiSkillVectorEnv`` (auto_reset=True).

    Contract (every tensor a CPU torch tensor with leading dim ``num_envs``, envs in a fixed order):

    - ``reset(seed=, options=)`` -> ``(obs, info)``. An int seed gives env i the seed
      ``seed + i``, a list one seed per env being reset; without one, an env's first reset uses
      ``__init__``'s ``seed + i`` and later resets are unseeded. ``options["env_idx"]`` resets
      only those envs (the obs returned is still the whole batch); option values that are
      tensors/arrays with a leading dim equal to the number of envs being reset are split row by
      row (row k, as [1, ...], to the k-th env being reset), other values go to every env.
    - ``step(actions [N, *action_shape])`` -> ``(obs, reward float32 [N], terminated bool [N],
      truncated bool [N], info)``. Truncation is ManiSkill's time limit. Same-step partial
      auto-reset: a done env (terminated or truncated; terminations are forced False with
      ``ignore_terminations``) is reset inside the step and its obs row is the new episode's first
      obs; then ``info["final_observation"]`` / ``info["final_info"]`` are the batched obs / info of
      all envs before that reset, and ``info["_final_info"]``, ``info["_final_observation"]``,
      ``info["_elapsed_steps"]`` the done mask. These keys are absent when no env is done.
    - obs: the env's obs for its ``obs_mode`` (nested dicts of tensors, or a flat tensor),
      concatenated leaf by leaf; info: tensor values batched, plain values kept when all envs agree.
    - ``call(name, *args, **kwargs)``: per-env list of ``getattr(env.unwrapped, name)(...)`` (or the
      attribute's value). A worker exception is raised here as RuntimeError with its traceback.

    Workers are started with the ``spawn`` method, so a script creating this must guard its entry
    point with ``if __name__ == "__main__":``. Use it as a context manager or call :meth:`close`.
    """

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        num_workers: int | None = None,
        env_kwargs: dict | None = None,
        seed: int = 0,
        ignore_terminations: bool = False,
    ):
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"CpuVectorEnv: num_envs must be an int >= 1, got {num_envs!r}")
        num_envs = int(num_envs)
        if num_workers is None:
            num_workers = min(num_envs, os.cpu_count() or 1)
        if not isinstance(num_workers, (int, np.integer)) or not 1 <= num_workers <= num_envs:
            raise ValueError(
                "CpuVectorEnv: num_workers must be an int in "
                f"[1, num_envs={num_envs}], got {num_workers!r}"
            )
        env_kwargs = dict(env_kwargs or {})
        env_kwargs.setdefault("obs_mode", "state_dict")
        if "num_envs" in env_kwargs:
            raise ValueError("CpuVectorEnv: pass num_envs as the argument, not in env_kwargs")
        backend = env_kwargs.pop("sim_backend", "physx_cpu")
        if backend not in ("physx_cpu", "cpu", "auto"):
            raise ValueError(
                f"CpuVectorEnv: env_kwargs sim_backend must be physx_cpu, got {backend!r}"
            )

        self.env_id = env_id
        self.num_envs = num_envs
        self.num_workers = int(num_workers)
        self.env_kwargs = env_kwargs
        self.seed = int(seed)
        self.ignore_terminations = bool(ignore_terminations)
        self.device = torch.device("cpu")
        steps = env_kwargs.get("max_episode_steps")
        self.max_episode_steps: int | None = (
            int(steps) if steps is not None else registered_max_episode_steps(env_id)
        )
        self._closed = False
        self._procs: list = []
        self._conns: list = []

        # contiguous, as even as possible: the first (num_envs % num_workers) workers get one more
        base, extra = divmod(num_envs, self.num_workers)
        bounds, lo = [], 0
        for w in range(self.num_workers):
            hi = lo + base + (1 if w < extra else 0)
            bounds.append((lo, hi))
            lo = hi
        self._bounds = bounds
        self._owner = [(w, i - lo) for w, (lo, hi) in enumerate(bounds) for i in range(lo, hi)]
        self._seeded = [False] * num_envs
        self._was_reset = [False] * num_envs
        self._obs_parts: list = [None] * self.num_workers
        self._info_parts: list = [None] * self.num_workers

        ctx = mp.get_context("spawn")
        try:
            for lo, hi in bounds:
                parent_conn, child_conn = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker,
                    args=(child_conn, env_id, env_kwargs, list(range(lo, hi)), self.seed),
                    daemon=True,
                    name=f"CpuVectorEnv-{env_id}-{len(self._procs)}",
                )
                proc.start()
                child_conn.close()
                self._procs.append(proc)
                self._conns.append(parent_conn)
            spaces = self._gather(range(self.num_workers), "create envs")[0]
        except BaseException:
            self.close()
            raise
        self.single_action_space: gym.Space = spaces["single_action_space"]
        self.single_observation_space: gym.Space = spaces["single_observation_space"]
        self.action_space: gym.Space = batch_space(self.single_action_space, num_envs)
        self.observation_space: gym.Space = batch_space(self.single_observation_space, num_envs)

    # ------------------------------------------------------------------ plumbing
    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def worker_pids(self) -> list[int]:
        return [p.pid for p in self._procs]

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("CpuVectorEnv is closed")

    def _gather(self, workers, what: str) -> list:
        """Receive one reply from each of ``workers`` (all of them, even after an error), then raise
        the first error as RuntimeError."""
        results, errors = [], []
        for w in workers:
            try:
                status, payload = self._conns[w].recv()
            except (EOFError, OSError) as e:
                self._procs[w].join(timeout=1.0)
                errors.append(
                    f"worker {w} (pid {self._procs[w].pid}) died during {what}, "
                    f"exit code {self._procs[w].exitcode}: {e!r}"
                )
                results.append(None)
                continue
            if status == "error":
                errors.append(
                    f"worker {w} (pid {self._procs[w].pid}) failed during {what}:\n{payload}"
                )
                results.append(None)
            else:
                results.append(payload)
        if errors:
            raise RuntimeError("CpuVectorEnv(" + self.env_id + "): " + "\n".join(errors))
        return results

    def _send(self, w: int, msg) -> None:
        try:
            self._conns[w].send(msg)
        except (BrokenPipeError, OSError) as e:
            raise RuntimeError(
                f"CpuVectorEnv({self.env_id}): worker {w} (pid {self._procs[w].pid}) is gone, "
                f"exit code {self._procs[w].exitcode}: {e!r}"
            ) from e

    # ------------------------------------------------------------------ API
    def reset(
        self, *, seed: int | Sequence[int] | None = None, options: dict | None = None
    ) -> tuple[Any, dict]:
        self._check_open()
        options = dict(options or {})
        if "env_idx" in options:
            raw = options["env_idx"]
            if isinstance(raw, torch.Tensor):
                raw = raw.detach().cpu().numpy()
            idx = np.asarray(raw).reshape(-1)
            if idx.dtype == bool:
                if idx.shape[0] != self.num_envs:
                    raise ValueError(
                        f"env_idx mask must have {self.num_envs} entries, got {idx.shape[0]}"
                    )
                idx = np.nonzero(idx)[0]
            idx = [int(i) for i in idx]
            if any(not 0 <= i < self.num_envs for i in idx) or len(set(idx)) != len(idx):
                raise ValueError(
                    f"env_idx must be distinct indices in [0, {self.num_envs}), got {idx}"
                )
        else:
            idx = list(range(self.num_envs))
        n = len(idx)
        if isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in idx]
        elif seed is None:
            seeds = [None if self._seeded[i] else self.seed + i for i in idx]
        else:
            seeds = [int(s) for s in seed]
            if len(seeds) != n:
                raise ValueError(
                    f"reset: seed list has {len(seeds)} entries for {n} envs being reset"
                )
        if not all(self._was_reset[i] or i in idx for i in range(self.num_envs)):
            raise ValueError(
                "reset: the first reset must reset every env (options['env_idx'] covers "
                f"only {idx} of {self.num_envs})"
            )
        rows = _split_options(options, n)
        jobs: dict[int, list] = {}
        for k, i in enumerate(idx):
            w, j = self._owner[i]
            jobs.setdefault(w, []).append((j, seeds[k], _encode(rows[k])))
            if seeds[k] is not None:
                self._seeded[i] = True
        workers = sorted(jobs)
        for w in workers:
            self._send(w, ("reset", jobs[w]))
        results = self._gather(workers, "reset")
        for i in idx:
            self._was_reset[i] = True
        for w, (obs, info) in zip(workers, results):
            self._obs_parts[w], self._info_parts[w] = obs, info
        return _decode(_merge(self._obs_parts)), _decode(_merge(self._info_parts))

    def step(
        self, actions: torch.Tensor | np.ndarray
    ) -> tuple[Any, torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        self._check_open()
        if isinstance(actions, dict):
            raise TypeError("CpuVectorEnv.step: dict actions are not supported")
        if isinstance(actions, torch.Tensor):
            actions = actions.detach().cpu().numpy()
        dtype = getattr(self.single_action_space, "dtype", None) or np.float32
        actions = np.asarray(actions, dtype=dtype)
        expected = (self.num_envs, *self.single_action_space.shape)
        if actions.shape != expected:
            raise ValueError(
                f"CpuVectorEnv.step: actions must have shape {expected}, got {actions.shape}"
            )
        for w, (lo, hi) in enumerate(self._bounds):
            self._send(w, ("step", (actions[lo:hi], self.ignore_terminations)))
        replies = self._gather(range(self.num_workers), "step")
        for w, r in enumerate(replies):
            self._obs_parts[w], self._info_parts[w] = r["obs"], r["info"]
        reward = torch.from_numpy(np.concatenate([r["reward"] for r in replies]))
        terminated = torch.from_numpy(np.concatenate([r["terminated"] for r in replies]))
        truncated = torch.from_numpy(np.concatenate([r["truncated"] for r in replies]))
        obs = _decode(_merge(self._obs_parts))
        info = _decode(_merge(self._info_parts))
        done = terminated | truncated
        if bool(done.any()):
            info["final_observation"] = _decode(
                _merge([r["obs"] if r["final_obs"] is None else r["final_obs"] for r in replies])
            )
            info["final_info"] = _decode(
                _merge([r["info"] if r["final_info"] is None else r["final_info"] for r in replies])
            )
            info["_final_info"] = done
            info["_final_observation"] = done.clone()
            info["_elapsed_steps"] = done.clone()
        return obs, reward, terminated, truncated, info

    def call(self, name: str, *args, **kwargs) -> list:
        self._check_open()
        payload = (name, _encode(args), _encode(kwargs))
        for w in range(self.num_workers):
            self._send(w, ("call", payload))
        return [
            _decode(x)
            for part in self._gather(range(self.num_workers), f"call({name!r})")
            for x in part
        ]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for conn, proc in zip(self._conns, self._procs):
            if proc.is_alive():
                try:
                    conn.send(("close", None))
                except (BrokenPipeError, OSError):
                    pass
        for conn, proc in zip(self._conns, self._procs):
            try:
                if conn.poll(5.0):
                    conn.recv()
            except (EOFError, OSError):
                pass
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=2.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
            conn.close()

    def __enter__(self) -> CpuVectorEnv:  # noqa: PYI034
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        with contextlib.suppress(Exception):
            self.close()

    def __repr__(self) -> str:
        return (
            f"CpuVectorEnv({self.env_id!r}, num_envs={self.num_envs}, "
            f"num_workers={self.num_workers}, closed={self._closed})"
        )


def make_batched_env(
    env_id: str,
    num_envs: int,
    sim_backend: str = "auto",
    seed: int = 0,
    *,
    ignore_terminations: bool = False,
    num_workers: int | None = None,
    **env_kwargs: Any,
):
    """A batched env of ``num_envs`` copies of ``env_id`` with the contract of
    :class:`CpuVectorEnv`.

    ``sim_backend`` "gpu" (alias "physx_cuda"), or "auto" when ``torch.cuda.is_available()``:
    ``ManiSkillVectorEnv(gym.make(env_id, num_envs=num_envs, sim_backend="physx_cuda",
    **env_kwargs), auto_reset=True, ignore_terminations=ignore_terminations)``, reset once with
    ``seed`` and given a ``max_episode_steps`` attribute (``num_workers`` is ignored). "cpu"
    (alias "physx_cpu"), or "auto" without CUDA: ``CpuVectorEnv(env_id, num_envs, num_workers,
    env_kwargs, seed, ignore_terminations)``. Any other value raises ValueError; "gpu" without
    CUDA raises RuntimeError.
    """
    if sim_backend not in ("auto", *_CPU_ALIASES, *_GPU_ALIASES):
        raise ValueError(
            f"make_batched_env: unknown sim_backend {sim_backend!r}; valid: "
            f"{', '.join(repr(v) for v in VALID_SIM_BACKENDS)} (aliases 'physx_cpu', 'physx_cuda')"
        )
    if "num_envs" in env_kwargs or "sim_backend" in env_kwargs:
        raise ValueError(
            "make_batched_env: pass num_envs and sim_backend as arguments, not env kwargs"
        )
    use_gpu = sim_backend in _GPU_ALIASES or (sim_backend == "auto" and torch.cuda.is_available())
    if not use_gpu:
        return CpuVectorEnv(
            env_id,
            num_envs,
            num_workers=num_workers,
            env_kwargs=env_kwargs,
            seed=seed,
            ignore_terminations=ignore_terminations,
        )
    if not torch.cuda.is_available():
        raise RuntimeError(
            f"make_batched_env: sim_backend={sim_backend!r} needs CUDA, which torch cannot find"
        )
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    import roboseek_ms  # noqa: F401  (registers the envs)

    env_kwargs.setdefault("obs_mode", "state_dict")
    env = gym.make(env_id, num_envs=num_envs, sim_backend="physx_cuda", **env_kwargs)
    venv = ManiSkillVectorEnv(env, auto_reset=True, ignore_terminations=ignore_terminations)
    steps = env_kwargs.get("max_episode_steps")
    venv.max_episode_steps = (
        int(steps) if steps is not None else registered_max_episode_steps(env_id)
    )
    venv.reset(seed=seed)
    return venv
