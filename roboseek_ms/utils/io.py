"""Atomic writes: a temporary file beside the target, then a rename, so that no reader ever
sees a half-written report or checkpoint."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def save_atomic(obj, path: str | os.PathLike) -> None:
    """JSON for ``.json`` paths (``default=str`` for paths and the like), ``torch.save`` otherwise."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}-", dir=path.parent)
    os.close(fd)
    try:
        if path.suffix == ".json":
            Path(tmp).write_text(json.dumps(obj, indent=2, default=str))
        else:
            import torch

            torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
