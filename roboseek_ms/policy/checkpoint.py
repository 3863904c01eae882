"""Loading actuator checkpoints, and the packaged ones.

Every checkpoint is read with ``torch.load(weights_only=True)``: tensors, containers and plain
values only, so a crafted file cannot run code while it is unpickled. The file, its robot and its
architecture are checked before any weight is used."""

from __future__ import annotations

import contextlib
import pickle
from pathlib import Path

import numpy as np
import torch

from roboseek_ms.policy.actor_critic import ActorCritic, ActuatorConfig

PACKAGED_DIR = Path(__file__).resolve().parents[1] / "checkpoints"
FORMAT = "roboseek-actuator/1"
# Checkpoints written before the NumPy RNG state was stored as a tensor hold one ndarray of
# uint32 (np.random.get_state()); these are the only globals such a file needs besides torch's.
_NP_CORE = np._core if hasattr(np, "_core") else np.core  # numpy 2 / 1.26
_LEGACY_NUMPY = [_NP_CORE.multiarray._reconstruct, np.ndarray, np.dtype, np.dtypes.UInt32DType]
# fields that shape the network: a checkpoint's weights fit a config only where these agree
ARCH_FIELDS = ("num_joints", "arch", "joint_encoding", "embed_dim", "num_layers", "num_heads", "ff_dim",
               "head_hidden", "mlp_hidden")


def packaged_checkpoint(uid: str) -> Path:
    path = PACKAGED_DIR / f"actuator_{uid}.pt"
    if not path.exists():
        have = sorted(p.name for p in PACKAGED_DIR.glob("actuator_*.pt")) if PACKAGED_DIR.exists() else []
        raise FileNotFoundError(f"no packaged actuator for robot {uid!r} at {path}; packaged: {have}")
    return path


def _legacy_numpy_allowed():
    if hasattr(torch.serialization, "safe_globals"):  # torch >= 2.5
        return torch.serialization.safe_globals(_LEGACY_NUMPY)
    return contextlib.nullcontext()


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint's dict, read weights-only; ``ValueError`` naming the file when it is missing
    a field, truncated, foreign, or would need anything but tensors and plain values to load."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if not path.is_file():
        raise ValueError(f"checkpoint {path}: not a file")
    try:
        with _legacy_numpy_allowed():
            state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:  # what weights_only refuses: code or foreign classes
        why = next((line.strip() for line in str(e).splitlines() if "Unsupported" in line), None)
        if why is None:
            raise ValueError(f"checkpoint {path}: cannot be read as a torch checkpoint ({str(e)[:300]})") from e
        raise ValueError(f"checkpoint {path}: refused, it needs more than tensors and plain values to load "
                         f"({why})") from e
    except Exception as e:  # a truncated or foreign file
        raise ValueError(f"checkpoint {path}: cannot be read as a torch checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(state, dict) or "actuator_config" not in state:
        raise ValueError(f"checkpoint {path}: field 'actuator_config' missing; not a roboseek actuator checkpoint")
    if state.get("format", FORMAT) != FORMAT:
        raise ValueError(f"checkpoint {path}: field 'format' is {state['format']!r}, expected {FORMAT!r}")
    if not isinstance(state["actuator_config"], dict):
        raise ValueError(f"checkpoint {path}: field 'actuator_config' is not a dict")
    weights = state["ppo"].get("policy") if isinstance(state.get("ppo"), dict) else state.get("policy")
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        raise ValueError(f"checkpoint {path}: field 'policy' (or 'ppo.policy') missing or not a dict of tensors")
    return state


def checkpoint_config(state: dict, path) -> ActuatorConfig:
    try:
        return ActuatorConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in state["actuator_config"].items()})
    except (TypeError, ValueError) as e:
        raise ValueError(f"checkpoint {path}: field 'actuator_config' is invalid ({e})") from e


def checkpoint_robot(state: dict) -> str | None:
    """The robot uid a checkpoint was trained for, where it records one."""
    extra = (state.get("runner_config") or {}).get("extra_config") or {}
    return state.get("robot") or extra.get("robot")


def check_checkpoint(state: dict, path, robot: str | None = None, num_joints: int | None = None,
                     actuator: ActuatorConfig | None = None) -> ActuatorConfig:
    """The checkpoint's actuator config, after checking that it was trained for ``robot`` (with
    ``num_joints`` arm joints) and, given ``actuator``, that its network has the same shape."""
    cfg = checkpoint_config(state, path)
    have = checkpoint_robot(state)
    if robot is not None and have is not None and have != robot:
        raise ValueError(f"checkpoint {path}: field 'robot' is {have!r}, this run's robot is {robot!r}")
    if num_joints is not None and cfg.num_joints != num_joints:
        raise ValueError(f"checkpoint {path}: field 'actuator_config.num_joints' is {cfg.num_joints}, "
                         f"this run's robot {robot!r} has {num_joints} arm joints")
    if actuator is not None:
        for k in ARCH_FIELDS:
            if getattr(cfg, k) != getattr(actuator, k):
                raise ValueError(f"checkpoint {path}: field 'actuator_config.{k}' is {getattr(cfg, k)!r}, "
                                 f"this run's is {getattr(actuator, k)!r}")
    return cfg


def checkpoint_weights(state: dict) -> dict:
    return state["ppo"]["policy"] if "ppo" in state else state["policy"]


def load_weights(policy: ActorCritic, weights: dict, source) -> None:
    """Load ``weights`` into ``policy``. Only the TCP-frame keypoint encoder may be missing (a
    checkpoint trained without ``relative_keypoint`` fine-tuned with it: that encoder starts at
    zero, so the behaviour is the checkpoint's); anything else that differs is an error."""
    try:
        missing, unexpected = policy.load_state_dict(weights, strict=False)
    except RuntimeError as e:  # same names, other shapes
        raise ValueError(f"checkpoint {source}: weights do not fit this actuator config ({str(e)[:400]})") from e
    bad = [k for k in missing if not k.startswith("relative_encoder.")]
    if bad or unexpected:
        raise ValueError(f"checkpoint {source}: weights do not fit this actuator config "
                         f"(missing {bad[:4]}, unexpected {list(unexpected)[:4]})")


def load_actuator(path: str | Path, robot: str | None = None) -> tuple[ActorCritic, dict]:
    """-> (policy in eval mode, the checkpoint's metadata); ``robot``: refuse a checkpoint
    trained for another robot."""
    path = Path(path)
    state = read_checkpoint(path)
    cfg = check_checkpoint(state, path, robot=robot)
    policy = ActorCritic(cfg)
    weights = checkpoint_weights(state)
    try:
        policy.load_state_dict(weights)
    except RuntimeError as e:
        raise ValueError(f"checkpoint {path}: weights do not fit its own 'actuator_config' ({str(e)[:400]})") from e
    policy.eval()
    meta = {k: v for k, v in state.items() if k not in ("ppo", "policy", "obs", "env_state", "torch_rng", "numpy_rng")}
    return policy, meta
