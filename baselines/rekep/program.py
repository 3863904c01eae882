"""ReKep constraint programs in ReKep's file format, read and checked.

A program is a folder, as ReKep's ``ConstraintGenerator`` writes what the VLM answered
(huangwl18/ReKep @ 7ec6480, ``vlm_query/pen/``):

- ``metadata.json``: ``num_stages``, ``grasp_keypoints`` and ``release_keypoints`` (one keypoint
  index or -1 per stage), and here also ``keypoints`` (what each index is: which task step's
  perceived keypoint, and on which object; ReKep numbers the candidates it drew on the image, our
  candidates are the pointing prior's answers; ``"tool": true`` asks for the step's tool point,
  ``TaskStep.tool``, instead of its keypoint) and ``judged_steps`` (which of the task's steps each
  stage belongs to, for the harness's judge);
- ``stage{i}_subgoal_constraints.txt`` and ``stage{i}_path_constraints.txt`` (i from 1): Python
  functions ``stage{i}_subgoal_constraint{j}(end_effector, keypoints)`` /
  ``stage{i}_path_constraint{j}(end_effector, keypoints)`` returning a cost, satisfied when
  ``<= 0``. A missing path file means no path constraints.

The code runs as ReKep's ``exec_safe`` runs it: the strings ``import`` and ``__`` are refused,
only ``np`` and ``get_grasping_cost_by_keypoint_idx(i)`` (0 when the object owning keypoint ``i``
is held, else 1) are in scope. Every error names the file, and the function or field.
"""

from __future__ import annotations

import ast
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

PROGRAMS = Path(__file__).parent / "programs"
BANNED = ("import", "__")


class ProgramError(ValueError):
    """A constraint program that cannot be used."""


@dataclass
class Stage:
    index: int
    subgoal: list[Callable]
    path: list[Callable]
    subgoal_names: list[str]
    path_names: list[str]
    grasp_keypoint: int
    release_keypoint: int
    judged_step: str


@dataclass
class Program:
    path: Path
    meta: dict
    stages: list[Stage]
    keypoints: list[dict]
    grasp_state: dict
    """The live ``{object: held}`` the programs' ``get_grasping_cost_by_keypoint_idx`` reads."""

    @property
    def num_keypoints(self) -> int:
        return len(self.keypoints)

    def keypoint_object(self, i: int) -> str:
        return self.keypoints[i]["object"]


def program_dir(name: str) -> Path:
    d = PROGRAMS / name
    if not (d / "metadata.json").is_file():
        have = sorted(p.name for p in PROGRAMS.iterdir() if (p / "metadata.json").is_file())
        raise ProgramError(f"no ReKep constraint program {name!r} in {PROGRAMS}; have {have}")
    return d


def _load_functions(path: Path, prefix: str, scope: dict) -> tuple[list[Callable], list[str]]:
    text = path.read_text()
    for bad in BANNED:
        if bad in text:
            line = next(i for i, s in enumerate(text.splitlines(), 1) if bad in s)
            raise ProgramError(f"{path}: line {line}: {bad!r} is not allowed in a constraint program (exec_safe)")
    try:
        tree = ast.parse(text, filename=str(path))
    except SyntaxError as e:
        raise ProgramError(f"{path}: line {e.lineno}: syntax error: {e.msg}") from None
    names = []
    for node in tree.body:
        if not isinstance(node, ast.FunctionDef):
            raise ProgramError(f"{path}: line {node.lineno}: only function definitions are allowed at the top level, "
                               f"found {type(node).__name__}")
        m = re.fullmatch(rf"{prefix}(\d+)", node.name)
        if m is None:
            raise ProgramError(f"{path}: function {node.name!r}: expected the name {prefix}<j>")
        args = [a.arg for a in node.args.args]
        if args != ["end_effector", "keypoints"]:
            raise ProgramError(f"{path}: function {node.name!r}: arguments {args}, expected (end_effector, keypoints)")
        names.append(node.name)
    env = dict(scope)
    exec(compile(tree, str(path), "exec"), env)  # noqa: S102 (checked above, as ReKep's exec_safe)
    return [env[n] for n in names], names


def load_program(path: str | Path, check: bool = True) -> Program:
    """The program in folder ``path`` (module docstring); ``check`` runs each function once on
    zero keypoints and requires a finite scalar."""
    path = Path(path)
    meta_path = path / "metadata.json"
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise ProgramError(f"{meta_path}: no such file (a ReKep program folder holds metadata.json)") from None
    except json.JSONDecodeError as e:
        raise ProgramError(f"{meta_path}: not JSON ({e})") from None
    for key in ("num_stages", "grasp_keypoints", "release_keypoints", "keypoints", "judged_steps"):
        if key not in meta:
            raise ProgramError(f"{meta_path}: missing field {key!r}")
    n = meta["num_stages"]
    if not isinstance(n, int) or n < 1:
        raise ProgramError(f"{meta_path}: field 'num_stages' must be a positive integer, got {n!r}")
    kps = meta["keypoints"]
    if not isinstance(kps, list) or not all(isinstance(k, dict) and {"step", "object"} <= set(k) for k in kps):
        raise ProgramError(f"{meta_path}: field 'keypoints' must be a list of {{'step', 'object'}}, got {kps!r}")
    for i, k in enumerate(kps):
        if not isinstance(k.get("tool", False), bool):
            raise ProgramError(f"{meta_path}: field 'keypoints', entry {i}: 'tool' must be true or false (the "
                               f"step's tool point instead of its keypoint), got {k['tool']!r}")
    for key in ("grasp_keypoints", "release_keypoints", "judged_steps"):
        v = meta[key]
        if not isinstance(v, list) or len(v) != n:
            raise ProgramError(f"{meta_path}: field {key!r} must list one entry per stage ({n}), got {v!r}")
    for key in ("grasp_keypoints", "release_keypoints"):
        for s, v in enumerate(meta[key], 1):
            if not isinstance(v, int) or not -1 <= v < len(kps):
                raise ProgramError(f"{meta_path}: field {key!r}, stage {s}: {v!r} is neither -1 nor a keypoint index "
                                   f"0..{len(kps) - 1}")
    grasp_state: dict = {}

    def get_grasping_cost_by_keypoint_idx(i):
        return 0.0 if grasp_state.get(kps[int(i)]["object"], False) else 1.0

    scope = {"np": np, "get_grasping_cost_by_keypoint_idx": get_grasping_cost_by_keypoint_idx}
    stages = []
    for s in range(1, n + 1):
        sub_path = path / f"stage{s}_subgoal_constraints.txt"
        if not sub_path.is_file():
            raise ProgramError(f"{sub_path}: no such file (stage {s} of num_stages {n})")
        sub, sub_names = _load_functions(sub_path, f"stage{s}_subgoal_constraint", scope)
        path_file = path / f"stage{s}_path_constraints.txt"
        pth, pth_names = _load_functions(path_file, f"stage{s}_path_constraint", scope) if path_file.is_file() else ([], [])
        g = meta["grasp_keypoints"][s - 1]
        if g != -1 and len(sub) != 1:
            raise ProgramError(f"{sub_path}: stage {s} is a grasp stage (grasp_keypoints {g}) and must have exactly one "
                               f"sub-goal constraint, has {len(sub)} ({sub_names})")
        stages.append(Stage(s, sub, pth, sub_names, pth_names, g, meta["release_keypoints"][s - 1],
                            str(meta["judged_steps"][s - 1])))
    prog = Program(path, meta, stages, kps, grasp_state)
    if check:
        ee, k = np.zeros(3), np.zeros((len(kps), 3)) + np.arange(len(kps))[:, None] * 0.1
        for st in stages:
            for fn, name, file in [(f, nm, "subgoal") for f, nm in zip(st.subgoal, st.subgoal_names)] + [
                    (f, nm, "path") for f, nm in zip(st.path, st.path_names)]:
                where = path / f"stage{st.index}_{file}_constraints.txt"
                try:
                    v = fn(ee, k)
                except Exception as e:  # noqa: BLE001 (any failure of the program is reported)
                    raise ProgramError(f"{where}: function {name!r} fails on {len(kps)} keypoints: "
                                       f"{type(e).__name__}: {e}") from None
                if np.ndim(v) != 0 or not np.isfinite(float(v)):
                    raise ProgramError(f"{where}: function {name!r} must return a finite scalar cost, got {v!r}")
    return prog


__all__ = ["PROGRAMS", "Program", "ProgramError", "Stage", "load_program", "program_dir"]
