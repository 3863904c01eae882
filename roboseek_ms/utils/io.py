"""Atomic writes: a temporary file beside the target, then a rename, so that no reader ever
sees a half-written report or checkpoint."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from dataclasses import fields
from pathlib import Path


def save_atomic(obj, path: str | os.PathLike) -> None:
    """JSON for ``.json`` paths (``default=str`` for paths and the like), ``torch.save`` otherwise;
    a callable ``obj`` is called with the temporary path and writes it itself."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        if callable(obj):
            obj(tmp)
        elif path.suffix == ".json":
            Path(tmp).write_text(json.dumps(obj, indent=2, default=str))
        else:
            import torch

            torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def read_json(path: Path, error: type[Exception] = ValueError) -> dict:
    """``path`` parsed, or ``error`` naming the file: missing, or not valid JSON."""
    if not path.exists():
        raise error(f"{path}: missing")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise error(f"{path}: not valid JSON ({e})") from e


@contextlib.contextmanager
def atomic_dir(out: str | os.PathLike, overwrite: bool = True):
    """Build a folder in a temporary sibling (yielded) that replaces ``out`` only when the block
    ends without an error; on an error nothing is left behind."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass overwrite=True)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    try:
        yield tmp
        if out.exists():
            shutil.rmtree(out)
        os.rename(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def config_from_dict(cls, value: dict, what: str):
    """A frozen dataclass config from a dict of its fields (lists become tuples); an unknown field
    is an error naming ``what`` and the valid fields."""
    known = {f.name for f in fields(cls)}
    if set(value) - known:
        raise ValueError(f"{what}: unknown field(s) {sorted(set(value) - known)}; valid: {sorted(known)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
