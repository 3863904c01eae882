"""The attention file (``attention.json``): what ``roboseek pipeline`` learns per step and a
method reads at trial time. One writer (:func:`write_attention`), one reader (:func:`read_attention`).

Format ``roboseek-attention/2``::

    {"format": "roboseek-attention/2", "env": ..., "robot": ..., "packages": ..., "prior": {...},
     "steps": {name: {"source": "perceived" | "derived",
                      "residual_in_keypoint_frame": [3],        # perceived: added to the perception
                      "offset": {"position": [3], "quat": [4]},  # derived: in the frame step's end TCP frame
                      "frame": name | null,
                      "prior": {"mean": [3], "cov": [[3x3]]}, "refined": {"mean": [3], "cov": [[3x3]]},
                      "accepted": bool, ...CEM figures}},
     "actuators": {name: checkpoint path},    # optional: the actuator trained for each step
     "actuator_variant": "full" | "no-dr" | "no-te"}  # with "actuators": the recipe they were trained by

Format ``/1`` (the first stage: residuals only) still reads; its steps are taken as perceived.
"""

from __future__ import annotations

import math
from pathlib import Path

from roboseek_ms.utils.io import read_json, save_atomic

FORMAT = "roboseek-attention/2"


def write_attention(path: Path, meta: dict, steps: dict) -> Path:
    return save_atomic({"format": FORMAT, **meta, "steps": steps}, Path(path))


def _finite(x, n: int) -> bool:
    try:
        return len(x) == n and all(math.isfinite(float(v)) for v in x)
    except TypeError:
        return False


def read_attention(path: Path | None, step_names: list[str]) -> tuple[dict, dict]:
    """(residuals {step: [3]}, offsets {step: (pos [3], quat [4])}) from an attention file or a
    ``roboseek cem`` report; errors name the file, the field and the value."""
    if path is None:
        return {}, {}
    d = read_json(Path(path))
    if isinstance(d.get("steps"), dict):
        items = d["steps"]
    elif "step" in d and ("residual_in_keypoint_frame" in d or "offset" in d):
        items = {d["step"]: d}
    else:
        raise ValueError(f"{path}: neither an attention file (field 'steps') nor a cem report (field 'step')")
    residuals, offsets = {}, {}
    for name, entry in items.items():
        if name not in step_names:
            raise KeyError(f"{path}: field 'steps.{name}': unknown step {name!r}; valid steps: {step_names}")
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: field 'steps.{name}' must be an object, got {entry!r}")
        if entry.get("offset") is not None:
            off = entry["offset"]
            p, q = (off.get("position"), off.get("quat")) if isinstance(off, dict) else (None, None)
            if not (_finite(p, 3) and _finite(q, 4)):
                raise ValueError(f"{path}: field 'steps.{name}.offset' must hold 'position' (3 numbers) and 'quat' "
                                 f"(4 numbers), got {off!r}")
            offsets[name] = ([float(x) for x in p], [float(x) for x in q])
            continue
        r = entry.get("residual_in_keypoint_frame")
        if not _finite(r, 3):
            raise ValueError(f"{path}: field 'steps.{name}.residual_in_keypoint_frame' must be 3 finite numbers, got {r!r}")
        residuals[name] = [float(x) for x in r]
    return residuals, offsets


def read_attention_packages(path: Path | None) -> str | None:
    """The reconstructed packages' folder an attention file was refined in (None: none named); a
    relative path is taken from the attention file's folder, so that a run folder can move."""
    if path is None:
        return None
    d = read_json(Path(path))
    pk = d.get("packages")
    if pk is None:
        return None
    if not isinstance(pk, str):
        raise ValueError(f"{path}: field 'packages' must be a folder path, got {pk!r}")
    folder = Path(path).parent / pk if not Path(pk).is_absolute() else Path(pk)
    if not folder.is_dir():
        raise FileNotFoundError(f"{path}: field 'packages' names {str(folder)!r}, which is not a folder")
    return str(folder)


def read_attention_rewards(path: Path | None) -> dict | None:
    """The provenance of the rewards an attention file (or a ``roboseek cem`` report) was refined
    with (``roboseek reward-gen``'s file, or the hand-written ones: files that name none); None
    without a file."""
    if path is None:
        return None
    return read_json(Path(path)).get("rewards", {"source": "hand-written"})


def read_attention_actuators(path: Path | None) -> dict[str, str]:
    """{step: checkpoint} of the actuators trained per step (``roboseek pipeline``'s
    :mod:`~roboseek_ms.loop.actuator_steps`), from the attention file's field ``actuators``; a
    relative path is taken from the attention file's folder. {} without a file or the field."""
    if path is None:
        return {}
    d = read_json(Path(path))
    acts = d.get("actuators")
    if acts is None:
        return {}
    if not isinstance(acts, dict):
        raise ValueError(f"{path}: field 'actuators' must map step names to checkpoint paths, got {acts!r}")
    out = {}
    for step, ck in acts.items():
        if not isinstance(ck, str):
            raise ValueError(f"{path}: field 'actuators.{step}' must be a checkpoint path, got {ck!r}")
        f = Path(ck) if Path(ck).is_absolute() else Path(path).parent / ck
        if not f.is_file():
            raise FileNotFoundError(f"{path}: field 'actuators.{step}' names {str(f)!r}, which is not a file")
        out[step] = str(f)
    return out


def read_attention_variant(path: Path | None) -> str | None:
    """The recipe the attention file's per-step actuators were trained by (``full``, ``no-dr``,
    ``no-te``: Table 2's variants); None without a file or without per-step actuators. A file with
    actuators and no variant field is from before the field, trained by the full recipe."""
    if path is None:
        return None
    d = read_json(Path(path))
    if d.get("actuators") is None:
        return None
    v = d.get("actuator_variant", "full")
    if v not in ("full", "no-dr", "no-te"):
        raise ValueError(f"{path}: field 'actuator_variant' must be 'full', 'no-dr' or 'no-te', got {v!r}")
    return v
