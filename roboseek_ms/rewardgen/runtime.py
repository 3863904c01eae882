"""What a step's task-completion reward may read and call, and how its code runs.

A reward is a function ``reward(s) -> [N] float tensor`` over a :class:`RewardState` ``s``: a
read-only, batched view of the sim world's state, named quantities with shapes and units that a
task declares (its ``REWARD_STATE``, :class:`Quantity`). The same view serves a live env (CEM and
training read it after a rollout) and recorded states (the sandbox and the scoring of generated
code read those), so a reward written against it runs on both.

Code from a language model runs with :func:`compile_reward`: no builtins beyond a small allow-list,
``torch`` and ``math`` replaced by namespaces holding only the allowed functions (the AST check of
:mod:`roboseek_ms.rewardgen.rules` refuses the rest first; this is the second wall).

This module imports nothing of ``roboseek_ms``: run as a script it is the sandbox's child process
(:mod:`roboseek_ms.rewardgen.sandbox`), which must not pay for the simulator's imports.
"""

from __future__ import annotations

import inspect
import math
import types
from dataclasses import dataclass
from typing import Callable

import torch

# ---------------------------------------------------------------------------------- allow-lists
TORCH_FUNCTIONS = frozenset("""
abs absolute acos all amax amin any asin atan atan2 clamp clip cos cosh cumsum dist exp expm1 eye full full_like
hypot isfinite isnan linspace log log1p log2 logical_and logical_not logical_or logical_xor max maximum mean min
minimum norm ones ones_like pow prod relu sigmoid sign sin sinh sqrt square stack std sum tanh tensor as_tensor
where zeros zeros_like cat arange exp2 floor ceil round rsqrt reciprocal neg negative sub add mul div
bool float32 float64 int64 long float double int32 pi e inf
""".split())
"""``torch.<name>`` a reward may use (pure tensor functions, constructors, dtypes, constants)."""
TORCH_NAMESPACES = {"linalg": frozenset({"norm", "vector_norm"})}
MATH_NAMES = frozenset("""
pi e tau inf sqrt exp log log1p cos sin tan atan atan2 acos asin tanh hypot radians degrees floor ceil fabs
""".split())
TENSOR_ATTRIBUTES = frozenset("""
abs all amax amin any argmax argmin bool clamp clamp_min clamp_max clip cos cumsum detach dim double exp float
flatten gather int isfinite isnan item logical_and logical_not logical_or long max mean min ndim neg norm numel
pow prod relu reshape shape sigmoid sign sin size sqrt square squeeze std sum tanh to unsqueeze unbind values
indices view dtype device T expand expand_as masked_fill where square sub add mul div
""".split())
"""Tensor methods and attributes a reward may use (``x.float()``, ``x.sum(-1)``, ``x.shape``)."""
def _torch_only_import(name, globals=None, locals=None, fromlist=(), level=0):
    """``__import__`` for torch's C code alone: some tensor operations import a torch module lazily
    through the calling frame's builtins (``PyImport_Import``), which are the program's. The
    program itself cannot reach it (the AST rules refuse imports and names starting with ``_``)."""
    if level != 0 or name.split(".")[0] != "torch":
        raise ImportError(f"reward code imports nothing ({name!r})")
    return __import__(name, globals, locals, fromlist, level)


BUILTINS = {"abs": abs, "min": min, "max": max, "float": float, "int": int, "bool": bool, "len": len,
            "range": range, "sum": sum, "round": round, "True": True, "False": False, "None": None}
"""The only builtins generated code sees."""
STATE_ATTRIBUTES = frozenset({"num_envs", "device"})
"""Attributes of the view beside the task's quantities."""


@dataclass(frozen=True)
class Quantity:
    """One named quantity of a task's reward state: ``s.<name>`` (or ``s.<name>(arg)`` where
    ``args`` names the choices, such as the parts of the scene), with its shape and unit."""

    name: str
    shape: str
    """``[N]``, ``[N, 3]`` or ``scalar`` (a float, the same for every env)."""
    unit: str
    """``m``, ``rad``, ``bool``, ..."""
    doc: str
    args: tuple[str, ...] = ()
    read: Callable | None = None
    """``(env, arg) -> tensor`` (``arg`` None without ``args``): how the live view reads it."""

    def __post_init__(self):
        if not self.name.isidentifier() or self.name.startswith("_"):
            raise ValueError(f"quantity name {self.name!r}: not a public identifier")
        if self.shape not in ("[N]", "[N, 3]", "[N, 4]", "scalar"):
            raise ValueError(f"quantity {self.name!r}: shape {self.shape!r}; valid: [N], [N, 3], [N, 4], scalar")

    def keys(self) -> list[str]:
        """The recorded keys: ``name``, or ``name/arg`` for each choice."""
        return [f"{self.name}/{a}" for a in self.args] if self.args else [self.name]

    def describe(self) -> str:
        call = f"s.{self.name}(" + " | ".join(repr(a) for a in self.args) + ")" if self.args else f"s.{self.name}"
        kind = "bool" if self.unit == "bool" else "float"
        return f"{call}: {self.shape} {kind}{'' if self.unit == 'bool' else ', ' + self.unit} -- {self.doc}"


def state_keys(quantities) -> list[str]:
    return [k for q in quantities for k in q.keys()]


class RewardState:
    """The read-only view a reward gets (module docstring). ``lookup(key)`` gives a quantity's
    value by its recorded key (:meth:`Quantity.keys`)."""

    __slots__ = ("_quantities", "_lookup", "num_envs", "device")

    def __init__(self, quantities, lookup: Callable[[str], object], num_envs: int, device):
        object.__setattr__(self, "_quantities", {q.name: q for q in quantities})
        object.__setattr__(self, "_lookup", lookup)
        object.__setattr__(self, "num_envs", int(num_envs))
        object.__setattr__(self, "device", device)

    def __getattr__(self, name: str):
        q = self._quantities.get(name)
        if q is None:
            raise AttributeError(f"the reward state has no {name!r}; valid: {sorted(self._quantities)}")
        if not q.args:
            return self._lookup(q.name)

        def value(arg: str):
            if arg not in q.args:
                raise ValueError(f"s.{q.name}({arg!r}): valid: {list(q.args)}")
            return self._lookup(f"{q.name}/{arg}")

        return value

    def __setattr__(self, name, value):
        raise AttributeError("the reward state is read-only")

    def __dir__(self):
        return sorted(self._quantities) + sorted(STATE_ATTRIBUTES)


def live_state(env, quantities) -> RewardState:
    """The view over a live env (its current state)."""
    by_key = {k: (q, k.split("/", 1)[1] if "/" in k else None) for q in quantities for k in q.keys()}

    def lookup(key):
        q, arg = by_key[key]
        return q.read(env, arg)

    return RewardState(quantities, lookup, env.num_envs, env.device)


def recorded_state(values: dict, quantities, num_envs: int, device=None) -> RewardState:
    """The view over recorded states: ``values[key]`` a tensor [num_envs, ...] (or a float for a
    scalar quantity)."""
    missing = [k for k in state_keys(quantities) if k not in values]
    if missing:
        raise KeyError(f"recorded states lack {missing}")
    return RewardState(quantities, values.__getitem__, num_envs, device or torch.device("cpu"))


def record_state(env, quantities) -> dict:
    """Every key of ``quantities`` read from the live env: {key: tensor [N, ...] on the CPU, or float}."""
    s = live_state(env, quantities)
    out = {}
    for key in state_keys(quantities):
        v = s._lookup(key)
        out[key] = float(v) if not isinstance(v, torch.Tensor) else v.detach().cpu().clone()
    return out


# --------------------------------------------------------------------------- running the code
def _namespace(names: frozenset, module, sub: dict | None = None) -> types.SimpleNamespace:
    ns = {n: getattr(module, n) for n in names if hasattr(module, n)}
    for k, allowed in (sub or {}).items():
        inner = getattr(module, k)
        ns[k] = types.SimpleNamespace(**{n: getattr(inner, n) for n in allowed})
    return types.SimpleNamespace(**ns)


SAFE_TORCH = _namespace(TORCH_FUNCTIONS, torch, TORCH_NAMESPACES)
SAFE_MATH = _namespace(MATH_NAMES, math)
FILENAME = "<reward>"
ENTRY = "reward"


def compile_reward(code: str) -> Callable[[RewardState], torch.Tensor]:
    """``code``'s ``reward`` function, defined with the allowed builtins, torch and math only.
    Check the code first (:func:`roboseek_ms.rewardgen.rules.check_program`)."""
    scope = {"__builtins__": {**BUILTINS, "__import__": _torch_only_import}, "torch": SAFE_TORCH, "math": SAFE_MATH}
    exec(compile(code, FILENAME, "exec"), scope)
    fn = scope.get(ENTRY)
    if not callable(fn):
        raise ValueError(f"the code defines no function {ENTRY!r}")
    return fn


class StateReward:
    """A step's reward over the reward state, as :class:`~roboseek_ms.tasks.steps.TaskStep` wants
    it (``env -> [N]``). ``provenance`` says where generated code came from (None: hand-written)."""

    def __init__(self, fn: Callable[[RewardState], torch.Tensor], quantities, code: str | None = None,
                 provenance: dict | None = None):
        self.fn, self.quantities, self.provenance = fn, tuple(quantities), provenance
        self._code = code

    @property
    def code(self) -> str:
        """The function's source (hand-written: read from its module), named ``reward``."""
        if self._code is None:
            lines = inspect.getsource(self.fn).splitlines(keepends=True)
            start = next(i for i, ln in enumerate(lines) if ln.lstrip().startswith("def "))  # past decorators
            src = "".join(lines[start:])
            self._code = src.replace(f"def {self.fn.__name__}(", f"def {ENTRY}(", 1)
        return self._code

    def __call__(self, env) -> torch.Tensor:
        return self.fn(live_state(getattr(env, "unwrapped", env), self.quantities))


def state_reward(quantities) -> Callable:
    """Decorator: a hand-written reward over the state view, usable as a step's reward."""
    return lambda fn: StateReward(fn, quantities)


# --------------------------------------------------------------------- the sandbox's child side
def _program_line(tb) -> int | None:
    line = None
    while tb is not None:
        if tb.tb_frame.f_code.co_filename == FILENAME:
            line = tb.tb_lineno
        tb = tb.tb_next
    return line


def check_result(out, num_envs: int, device) -> tuple[str, str] | None:
    """(rule, message) where ``out`` is not a finite [num_envs] float tensor on ``device``."""
    if not isinstance(out, torch.Tensor):
        return "result-type", f"the reward returned {type(out).__name__}, not a torch tensor"
    if tuple(out.shape) != (num_envs,):
        return "result-shape", f"the reward's shape is {list(out.shape)}, not [{num_envs}] (one value per env)"
    if not out.dtype.is_floating_point:
        return "result-dtype", f"the reward's dtype is {out.dtype}, not a float (use .float())"
    if out.device != torch.device(device):
        return "result-device", f"the reward is on {out.device}, the states on {device}"
    bad = int((~torch.isfinite(out)).sum())
    if bad:
        return "result-finite", f"{bad} of {num_envs} values are not finite (NaN or inf)"
    return None


def _check_device(fn, values: dict, quantities, n: int) -> tuple[str, str] | None:
    """The program again on states on the ``meta`` device (shapes, no data): a result that is not
    on it was built on a fixed device, not ``s.device`` (it would fail on the GPU simulator's
    states). Programs that need the data (``.item()``, ``if`` on a tensor) cannot run there: no verdict."""
    meta = {k: (torch.empty_like(v, device="meta") if isinstance(v, torch.Tensor) else v) for k, v in values.items()}
    try:
        out = fn(recorded_state(meta, quantities, n, torch.device("meta")))
    except Exception as e:
        if "expected device" in str(e) or "same device" in str(e):
            return "result-device", ("the reward mixes the states' tensors with tensors built on a fixed device "
                                     f"({str(e).splitlines()[0][:120]}): build them on s.device")
        return None
    if isinstance(out, torch.Tensor) and out.device != torch.device("meta"):
        return "result-device", f"the reward is on {out.device} whatever the states' device: build tensors on s.device"
    return None


def _child() -> None:
    """Read {code, states, quantities, num_envs, cpu_s, memory_mb, device_check} (JSON) on stdin, set the
    limits, run the reward on the states and print {ok, values} or {ok: false, rule, message, line}."""
    import json
    import resource
    import sys

    torch.set_num_threads(1)
    job = json.loads(sys.stdin.read())
    quantities = [Quantity(q["name"], q["shape"], q["unit"], "", tuple(q["args"])) for q in job["quantities"]]
    n = int(job["num_envs"])
    values = {k: (torch.tensor(v) if isinstance(v, list) else float(v)) for k, v in job["states"].items()}
    # limits after the imports: they bound the program, not torch's start-up
    used = resource.getrusage(resource.RUSAGE_SELF)
    cpu = int(math.ceil(used.ru_utime + used.ru_stime + job["cpu_s"]))
    resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu + 1))
    with open("/proc/self/statm") as f:
        vm = int(f.read().split()[0]) * resource.getpagesize()
    cap = vm + int(job["memory_mb"]) * 2 ** 20
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    result: dict
    try:
        fn = compile_reward(job["code"])
        out = fn(recorded_state(values, quantities, n))
        bad = check_result(out, n, "cpu") or (_check_device(fn, values, quantities, n) if job["device_check"]
                                              else None)
        if bad:
            result = {"ok": False, "rule": bad[0], "message": bad[1], "line": None}
        else:
            result = {"ok": True, "values": out.double().tolist()}
    except MemoryError as e:
        result = {"ok": False, "rule": "memory-limit", "line": _program_line(e.__traceback__),
                  "message": f"the program ran out of its {job['memory_mb']} MB"}
    except Exception as e:  # the program's own failure, reported with its line
        oom = isinstance(e, RuntimeError) and "allocate" in str(e)
        result = {"ok": False, "rule": "memory-limit" if oom else "runtime-error", "line": _program_line(e.__traceback__),
                  "message": (f"the program ran out of its {job['memory_mb']} MB ({str(e).splitlines()[0][:200]})"
                              if oom else f"{type(e).__name__}: {e}")}
    sys.stdout.write(json.dumps(result))
    sys.stdout.flush()


if __name__ == "__main__":
    _child()
