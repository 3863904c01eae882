"""Atomic writes: a temporary file or folder beside the target, then a rename, so that no reader
ever sees a half-written report, checkpoint or package.

Temporaries are named ``.<target>.tmp-<pid>-<random>``: a run killed mid-write (kill -9) leaves
one behind, and the next write of the same target removes those whose process is gone. What is
written follows the process umask, as a plain ``open`` would (tempfile alone makes 0600 / 0700)."""

from __future__ import annotations

import contextlib
import glob
import json
import os
import shutil
import tempfile
from dataclasses import fields
from pathlib import Path

TMP_TAG = ".tmp-"


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale_temporaries(target: str | os.PathLike) -> list[Path]:
    """Remove the temporaries of ``target`` that a killed run left beside it (their process is
    gone); returns what was removed."""
    target = Path(target)
    if not target.parent.is_dir():
        return []
    head = f".{target.name}{TMP_TAG}"
    removed = []
    for p in map(Path, glob.glob(os.path.join(glob.escape(str(target.parent)), glob.escape(head) + "*"))):
        pid = p.name[len(head):].split("-", 1)[0]
        if not pid.isdigit() or _pid_alive(int(pid)):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def temp_dir(target: str | os.PathLike, tag: str = "") -> Path:
    """A new empty folder beside ``target`` to be renamed onto it (mode per the umask); stale
    temporaries of ``target`` are removed first."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(target)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}{TMP_TAG}{os.getpid()}-{tag}", dir=target.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    return tmp


def temp_file(target: str | os.PathLike) -> Path:
    """A new empty file beside ``target`` to be renamed onto it (mode per the umask)."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(target)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}{TMP_TAG}{os.getpid()}-", suffix=target.suffix,
                               dir=target.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())
    return Path(tmp)


def save_atomic(obj, path: str | os.PathLike) -> None:
    """JSON for ``.json`` paths (``default=str`` for paths and the like), ``torch.save`` otherwise;
    a callable ``obj`` is called with the temporary path and writes it itself."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder; expected a file path")
    tmp = temp_file(path)
    try:
        if callable(obj):
            obj(str(tmp))
        elif path.suffix == ".json":
            tmp.write_text(json.dumps(obj, indent=2, default=str))
        else:
            import torch

            torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def check_output_path(path: str | os.PathLike | None, flag: str = "--report", suffix: str = ".json") -> None:
    """Before a run starts: ``path`` must end in ``suffix``, not be a folder, and its folder must
    exist or be creatable (the nearest existing ancestor is a writable folder). None passes."""
    if path is None:
        return
    path = Path(path)
    if path.suffix.lower() != suffix:
        raise ValueError(f"{flag} must name a {suffix} file, got {str(path)!r}")
    if path.is_dir():
        raise ValueError(f"{flag} {str(path)!r} is a folder; give a {suffix} file path")
    parent = path.absolute().parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{flag} {str(path)!r}: {parent} is a file, so its folder cannot be created")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {str(path)!r}: folder {parent} is not writable")


def read_json(path: Path, error: type[Exception] = ValueError, fmt: str | None = None) -> dict:
    """``path`` parsed, or ``error`` naming the file: missing, not valid JSON, or (with ``fmt``)
    its field 'format' is not ``fmt``."""
    if not path.exists():
        raise error(f"{path}: missing")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise error(f"{path}: not valid JSON ({e})") from e
    if fmt is not None and (not isinstance(data, dict) or data.get("format") != fmt):
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise error(f"{path}: field 'format' is {got!r}, want {fmt!r}")
    return data


@contextlib.contextmanager
def atomic_dir(out: str | os.PathLike, overwrite: bool = False):
    """Build a folder in a temporary sibling (yielded) that becomes ``out`` only when the block
    ends without an error; on an error nothing is left behind. An existing ``out`` is an error
    unless ``overwrite``; it is then swapped out by renames, so a kill leaves the old or the new
    folder at ``out``, never neither."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass --overwrite to replace it)")
    tmp = temp_dir(out)
    try:
        yield tmp
        if out.exists():
            old = temp_dir(out, "old-")
            os.rename(out, old / "x")
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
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
