"""Loading actuator checkpoints, and the packaged ones."""

from __future__ import annotations

from pathlib import Path

import torch

from roboseek_ms.policy.actor_critic import ActorCritic, ActuatorConfig

PACKAGED_DIR = Path(__file__).resolve().parents[1] / "checkpoints"


def packaged_checkpoint(uid: str) -> Path:
    path = PACKAGED_DIR / f"actuator_{uid}.pt"
    if not path.exists():
        have = sorted(p.name for p in PACKAGED_DIR.glob("actuator_*.pt")) if PACKAGED_DIR.exists() else []
        raise FileNotFoundError(f"no packaged actuator for robot {uid!r} at {path}; packaged: {have}")
    return path


def load_weights(policy: ActorCritic, weights: dict, source) -> None:
    """Load ``weights`` into ``policy``. Only the TCP-frame keypoint encoder may be missing (a
    checkpoint trained without ``relative_keypoint`` fine-tuned with it: that encoder starts at
    zero, so the behaviour is the checkpoint's); anything else that differs is an error."""
    missing, unexpected = policy.load_state_dict(weights, strict=False)
    bad = [k for k in missing if not k.startswith("relative_encoder.")]
    if bad or unexpected:
        raise ValueError(f"checkpoint {source}: weights do not fit this actuator config "
                         f"(missing {bad[:4]}, unexpected {list(unexpected)[:4]})")


def load_actuator(path: str | Path) -> tuple[ActorCritic, dict]:
    """-> (policy in eval mode, the checkpoint's metadata)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # a truncated or foreign file
        raise ValueError(f"checkpoint {path}: cannot be read as a torch checkpoint ({e})") from e
    if not isinstance(state, dict) or "actuator_config" not in state:
        raise ValueError(f"checkpoint {path}: field 'actuator_config' missing; not a roboseek actuator checkpoint")
    cfg = ActuatorConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in state["actuator_config"].items()})
    policy = ActorCritic(cfg)
    weights = state["ppo"]["policy"] if "ppo" in state else state["policy"]
    policy.load_state_dict(weights)
    policy.eval()
    meta = {k: v for k, v in state.items() if k not in ("ppo", "policy", "obs", "env_state", "torch_rng", "numpy_rng")}
    return policy, meta
