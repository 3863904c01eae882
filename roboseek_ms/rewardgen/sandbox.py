"""Validation of generated reward code, in the issue's order, each failure a
:class:`~roboseek_ms.rewardgen.rules.RewardRejected` naming its rule and line:

1. parse and the AST allow-list (:func:`~roboseek_ms.rewardgen.rules.check_program`);
2. a run in a separate process (``python -I``, an empty environment: no API key reaches it) with a
   CPU-time limit (``RLIMIT_CPU``), an address-space limit (``RLIMIT_AS``) set in the child once
   torch is imported, and a wall-clock timeout, on the step's recorded batched states;
3. the result a finite ``[N]`` float tensor on the states' device (and, where the program makes
   tensors of its own, run again on states on torch's ``meta`` device, on that one: tensors built
   on a fixed device would break on the GPU simulator's states);
4. its ranking of the recorded rollouts: the AUC of successes over failures, kept only at or above
   a threshold (default 0.9).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from roboseek_ms.rewardgen import runtime
from roboseek_ms.rewardgen.recordings import StepRollouts
from roboseek_ms.rewardgen.rules import RewardRejected, builds_tensors, check_program
from roboseek_ms.rewardgen.score import ranking_auc

AUC_THRESHOLD = 0.9


@dataclass(frozen=True)
class SandboxLimits:
    cpu_s: float = 5.0
    """CPU seconds the program may use (beyond the child's start-up)."""
    memory_mb: int = 1024
    """Address space the program may add to the child's after torch's import."""
    wall_s: float = 60.0
    """Wall-clock limit of the whole child, start-up included."""

    def __post_init__(self):
        if self.cpu_s <= 0 or self.memory_mb <= 0 or self.wall_s <= 0:
            raise ValueError(f"sandbox limits must be > 0, got {asdict(self)}")


def _quantity_json(quantities) -> list[dict]:
    return [{"name": q.name, "shape": q.shape, "unit": q.unit, "args": list(q.args)} for q in quantities]


def _child_env() -> dict:
    """Nothing of this process's environment (no API keys) but what loading torch may need."""
    return {"OMP_NUM_THREADS": "1", **{k: os.environ[k] for k in ("LD_LIBRARY_PATH",) if k in os.environ}}


def run_in_sandbox(code: str, quantities, rollouts: StepRollouts, limits: SandboxLimits = SandboxLimits(),
                   where: str = "reward code", device_check: bool = True) -> torch.Tensor:
    """The reward's values on the recorded states, computed in a child process under ``limits``
    (no AST check here: :func:`validate_reward` does that first); ``device_check``: the second run
    on meta-device states (its first operation loads torch's meta kernels, about 1.5 s here).
    Raises :class:`RewardRejected`."""
    job = {"code": code, "quantities": _quantity_json(quantities), "num_envs": rollouts.num_envs,
           "device_check": device_check,
           "states": {k: (v.tolist() if isinstance(v, torch.Tensor) else v) for k, v in rollouts.state.items()},
           "cpu_s": limits.cpu_s, "memory_mb": limits.memory_mb}
    try:
        proc = subprocess.run([sys.executable, "-I", str(Path(runtime.__file__).resolve())], input=json.dumps(job),
                              capture_output=True, text=True, timeout=limits.wall_s, env=_child_env())
    except subprocess.TimeoutExpired:
        raise RewardRejected("time-limit", f"the program ran past the sandbox's {limits.wall_s:g} s", None,
                             where) from None
    if proc.returncode in (-signal.SIGXCPU, -signal.SIGKILL):
        raise RewardRejected("cpu-limit", f"the program used more than its {limits.cpu_s:g} CPU seconds", None, where)
    try:
        res = json.loads(proc.stdout)
    except json.JSONDecodeError:
        tail = proc.stderr.strip().splitlines()[-1:] or ["no output"]
        oom = "MemoryError" in proc.stderr or "std::bad_alloc" in proc.stderr
        raise RewardRejected("memory-limit" if oom else "sandbox-crash",
                             f"the sandbox's child exited with {proc.returncode}: {tail[0][:300]}", None, where) from None
    if not res["ok"]:
        raise RewardRejected(res["rule"], res["message"], res.get("line"), where)
    return torch.tensor(res["values"], dtype=torch.float64)


def validate_reward(code: str, quantities, rollouts: StepRollouts, threshold: float = AUC_THRESHOLD,
                    limits: SandboxLimits = SandboxLimits(), where: str = "reward code") -> dict:
    """The four checks of the module docstring; returns the validation figures (AUC, counts, the
    time of each stage) or raises :class:`RewardRejected`."""
    t0 = time.perf_counter()
    tree = check_program(code, quantities, where)
    t1 = time.perf_counter()
    values = run_in_sandbox(code, quantities, rollouts, limits, where, device_check=builds_tensors(tree))
    t2 = time.perf_counter()
    auc = ranking_auc(values, rollouts.success)
    figures = {"auc": auc, "auc_threshold": threshold, "rollouts": rollouts.num_envs,
               "successes": int(rollouts.success.sum()), "failures": int((~rollouts.success).sum()),
               "ast_s": round(t1 - t0, 4), "sandbox_s": round(t2 - t1, 3), "limits": asdict(limits)}
    if rollouts.hand_written is not None:
        figures["auc_hand_written"] = ranking_auc(rollouts.hand_written, rollouts.success)
    if auc < threshold:
        raise RewardRejected("auc-threshold", f"it ranks successes above failures with AUC {auc:.3f} < {threshold:g} "
                             f"({figures['successes']} successes, {figures['failures']} failures)", None, where)
    figures["validation_s"] = round(time.perf_counter() - t0, 3)
    return figures
