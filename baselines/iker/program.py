"""IKER's reward programs: loading and checking (``programs/<task>.py``).

A program is a Python file in the form the VLM writes in IKER (Patel et al. 2025): per stage a
reward over keypoints, the end-effector pose and the gripper state, and a stage-done predicate on
the same terms (the notes' "stage-done predicate: a threshold on the program's own terms"). Its
header (``TASK``, ``KEYPOINTS``, ``STAGES``) says which task step each keypoint and stage belongs
to. It runs in a namespace holding ``torch`` and its own names only; like ReKep's ``exec_safe`` the
text may not contain ``import`` or double underscores. :func:`load_program` checks it all and runs
every stage's functions on a small batch; every error names the file and the function or field.
"""

from __future__ import annotations

import hashlib
import inspect
from dataclasses import dataclass, field
from pathlib import Path

import torch

PROGRAMS = Path(__file__).with_name("programs")
TASK_PROGRAMS = {"RoboSeek-DrawerPlacing-v1": PROGRAMS / "drawer_placing.py",
                 "RoboSeek-OvenPlacing-v1": PROGRAMS / "oven_placing.py",
                 "RoboSeek-PourMilk-v1": PROGRAMS / "pour_milk.py",
                 "RoboSeek-MicrowavePlacing-v1": PROGRAMS / "microwave_placing.py",
                 "RoboSeek-PourFood-v1": PROGRAMS / "pour_food.py",
                 "RoboSeek-Barbecue-v1": PROGRAMS / "barbecue.py",
                 "RoboSeek-DrawerPickOut-v1": PROGRAMS / "drawer_pick_out.py",
                 "RoboSeek-ScoopCereal-v1": PROGRAMS / "scoop_cereal.py"}
ARGS = ("ee_pos", "ee_rot", "kp", "frame", "gripper")
GRIPPER = ("open", "closed")
ENDS = (None, "close", "open")
BANNED = ("import", "__")


class ProgramError(ValueError):
    """A reward program that cannot be used (names the file and the function or field)."""


@dataclass(frozen=True)
class Stage:
    name: str
    step: str
    gripper: str
    observe: tuple[str, ...]
    max_steps: int
    end: str | None = None
    reward: object = field(default=None, repr=False, compare=False)
    done: object = field(default=None, repr=False, compare=False)


@dataclass(frozen=True)
class Program:
    path: Path
    task: str
    keypoints: dict
    stages: tuple[Stage, ...]
    digest: str

    def stages_of(self, step: str) -> list[Stage]:
        return [s for s in self.stages if s.step == step]

    def stage(self, name: str) -> Stage:
        for s in self.stages:
            if s.name == name:
                return s
        raise KeyError(f"{self.path}: no stage {name!r}; stages: {[s.name for s in self.stages]}")


def program_for(env_id: str) -> Path:
    if env_id not in TASK_PROGRAMS:
        raise ProgramError(f"iker: no reward program for task {env_id!r}; programs exist for {sorted(TASK_PROGRAMS)} "
                           f"(write one in {PROGRAMS.name}/ and add it to TASK_PROGRAMS)")
    return TASK_PROGRAMS[env_id]


def _dummy(keypoints, n: int = 3):
    g = torch.Generator().manual_seed(0)
    kp = {k: torch.rand(n, 3, generator=g) * 0.5 for k in keypoints}
    frame = {k: torch.linalg.qr(torch.randn(n, 3, 3, generator=g))[0] for k in keypoints}
    ee_rot = torch.linalg.qr(torch.randn(n, 3, 3, generator=g))[0]
    return torch.rand(n, 3, generator=g), ee_rot, kp, frame, torch.ones(n)


def load_program(path: str | Path, step_names: list[str] | None = None, env_id: str | None = None) -> Program:
    """Read, run and check the program at ``path`` (module docstring). ``step_names``: the task's
    steps (every ``KEYPOINTS`` and ``STAGES`` entry must name one); ``env_id``: the task it must be
    written for."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ProgramError(f"{path}: cannot read the reward program ({e})") from e
    for word in BANNED:
        if word in text:
            line = next(i for i, t in enumerate(text.splitlines(), 1) if word in t)
            raise ProgramError(f"{path}:{line}: the program may not contain {word!r} (it runs with torch and its "
                               f"own names only)")
    ns: dict = {"torch": torch, "__builtins__": _BUILTINS}
    try:
        exec(compile(text, str(path), "exec"), ns)
    except Exception as e:
        raise ProgramError(f"{path}: the program does not run ({type(e).__name__}: {e})") from e
    for name in ("TASK", "KEYPOINTS", "STAGES"):
        if name not in ns:
            raise ProgramError(f"{path}: field {name!r} missing (the header: TASK, KEYPOINTS, STAGES)")
    if env_id is not None and ns["TASK"] != env_id:
        raise ProgramError(f"{path}: field 'TASK' is {ns['TASK']!r}, not the task {env_id!r}")
    keypoints = ns["KEYPOINTS"]
    if not isinstance(keypoints, dict) or not keypoints:
        raise ProgramError(f"{path}: field 'KEYPOINTS' must be a non-empty dict name -> step, got {keypoints!r}")
    steps = set(step_names) if step_names is not None else None
    for k, st in keypoints.items():
        if steps is not None and st not in steps:
            raise ProgramError(f"{path}: KEYPOINTS[{k!r}] names step {st!r}; the task's steps: {sorted(steps)}")
    stages = []
    if not isinstance(ns["STAGES"], list) or not ns["STAGES"]:
        raise ProgramError(f"{path}: field 'STAGES' must be a non-empty list of dicts")
    args = _dummy(keypoints)
    for i, raw in enumerate(ns["STAGES"]):
        where = f"{path}: STAGES[{i}]"
        if not isinstance(raw, dict) or "name" not in raw:
            raise ProgramError(f"{where}: must be a dict with a 'name', got {raw!r}")
        name = raw["name"]
        unknown = sorted(set(raw) - {"name", "step", "gripper", "observe", "max_steps", "end"})
        if unknown:
            raise ProgramError(f"{where} ({name!r}): unknown field(s) {unknown}")
        if steps is not None and raw.get("step") not in steps:
            raise ProgramError(f"{where} ({name!r}): field 'step' is {raw.get('step')!r}; the task's steps: "
                               f"{sorted(steps)}")
        if raw.get("gripper") not in GRIPPER:
            raise ProgramError(f"{where} ({name!r}): field 'gripper' is {raw.get('gripper')!r}; valid: {list(GRIPPER)}")
        if raw.get("end") not in ENDS:
            raise ProgramError(f"{where} ({name!r}): field 'end' is {raw.get('end')!r}; valid: {list(ENDS)}")
        observe = raw.get("observe")
        if not observe or any(k not in keypoints for k in observe):
            raise ProgramError(f"{where} ({name!r}): field 'observe' is {observe!r}; each must be one of KEYPOINTS "
                               f"{sorted(keypoints)}")
        max_steps = raw.get("max_steps")
        if not isinstance(max_steps, int) or max_steps < 1:
            raise ProgramError(f"{where} ({name!r}): field 'max_steps' must be an int >= 1, got {max_steps!r}")
        fns = {}
        for kind in ("reward", "done"):
            fname = f"{kind}_{name}"
            fn = ns.get(fname)
            if not callable(fn):
                raise ProgramError(f"{path}: function {fname!r} missing (stage {name!r} needs reward_{name} and "
                                   f"done_{name})")
            params = tuple(inspect.signature(fn).parameters)
            if params != ARGS:
                raise ProgramError(f"{path}: function {fname!r} takes {params}; it must take {ARGS}")
            try:
                out = fn(*args)
            except Exception as e:
                raise ProgramError(f"{path}: function {fname!r} fails on a batch of 3 ({type(e).__name__}: {e})") from e
            if not isinstance(out, torch.Tensor) or tuple(out.shape) != (3,):
                shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
                raise ProgramError(f"{path}: function {fname!r} must return a [N] tensor, got {shape} for N = 3")
            if kind == "reward" and not bool(torch.isfinite(out).all()):
                raise ProgramError(f"{path}: function {fname!r} returns non-finite values {out.tolist()}")
            if kind == "done" and out.dtype != torch.bool:
                raise ProgramError(f"{path}: function {fname!r} must return a bool tensor, got {out.dtype}")
            fns[kind] = fn
        stages.append(Stage(name, raw["step"], raw["gripper"], tuple(observe), max_steps, raw.get("end"),
                            fns["reward"], fns["done"]))
    names = [s.name for s in stages]
    if len(set(names)) != len(names):
        raise ProgramError(f"{path}: stage names repeat: {names}")
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    return Program(path, ns["TASK"], dict(keypoints), tuple(stages), digest)


_BUILTINS = {n: getattr(__builtins__, n) if not isinstance(__builtins__, dict) else __builtins__[n]
             for n in ("abs", "min", "max", "len", "range", "float", "int", "bool", "dict", "list", "tuple", "zip",
                       "enumerate", "sum", "any", "all", "round", "isinstance", "ValueError", "KeyError",
                       "__import__")}  # torch itself imports lazily; the program text cannot name it
