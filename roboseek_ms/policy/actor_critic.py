"""The paper's actuator: keypoint token first, then one token per arm joint; light encoders to the
embedding; a transformer encoder (6 layers, 3 heads); actor and critic MLP heads on the keypoint
token's output; ELU; Gaussian actions that are relative joint angles per step (normalised to the
``pd_joint_delta_pos`` controller's [-1, 1]).

Ablations: ``joint_encoding="raw"`` feeds raw joint angles instead of (sin, cos);
``arch="mlp"`` is an MLP actor-critic of similar size on the same features.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from roboseek_ms.utils.geometry import quat_to_matrix


@dataclass(frozen=True)
class ActuatorConfig:
    num_joints: int
    """Arm joints (7 for the Gen3, 6 for the Piper): one token and one action each."""
    arch: str = "transformer"
    """"transformer" (the paper's) or "mlp" (ablation)."""
    joint_encoding: str = "trig"
    """"trig": (sin q, cos q, previous action) per joint; "raw": (q, previous action)."""
    embed_dim: int = 96
    num_layers: int = 6
    num_heads: int = 3
    ff_dim: int = 192
    head_hidden: tuple[int, ...] = (128, 64)
    mlp_hidden: tuple[int, ...] = (512, 512, 256)  # about the transformer's parameter count
    init_log_std: float = -1.0
    obs_noise_std: float = 0.0
    """Std of the Gaussian noise added to every network input while training (sim2real)."""
    relative_keypoint: bool = False
    """Also give the keypoint token the keypoint's pose in the TCP frame (needs ``tcp_pose`` in the
    inputs). The absolute pose alone makes the network solve IK implicitly to a few milliradians,
    and the packaged actuators stalled at 6 to 8 mm; in the TCP frame the features are zero at the
    goal, so holding there is simple to learn. Added to the token by its own encoder, whose last
    layer starts at zero: a checkpoint trained without it fine-tunes from the same behaviour."""

    def __post_init__(self):
        if self.num_joints < 1:
            raise ValueError(f"ActuatorConfig.num_joints must be >= 1, got {self.num_joints}")
        if self.arch not in ("transformer", "mlp"):
            raise ValueError(f"ActuatorConfig.arch must be 'transformer' or 'mlp', got {self.arch!r}")
        if self.joint_encoding not in ("trig", "raw"):
            raise ValueError(f"ActuatorConfig.joint_encoding must be 'trig' or 'raw', got {self.joint_encoding!r}")
        if self.embed_dim % self.num_heads:
            raise ValueError(f"ActuatorConfig.embed_dim ({self.embed_dim}) must divide by num_heads ({self.num_heads})")
        if self.obs_noise_std < 0:
            raise ValueError(f"ActuatorConfig.obs_noise_std must be >= 0, got {self.obs_noise_std}")

    def as_dict(self) -> dict:
        return asdict(self)

    @property
    def joint_feature_dim(self) -> int:
        return 3 if self.joint_encoding == "trig" else 2


KEYPOINT_FEATURE_DIM = 9  # position (3) + the rotation's first two columns (6D, continuous)
RELATIVE_POS_SCALE = 10.0  # 1 cm -> 0.1; clamped to [-1, 1] (10 cm): far off, the absolute pose leads
RELATIVE_ROT_SCALE = 3.0


def actuator_inputs(obs: dict, num_joints: int) -> dict[str, torch.Tensor]:
    """The actuator's inputs from a Reach observation (``obs_mode="state_dict"``), batched."""
    extra = obs["extra"]
    out = {
        "joint_sin": extra["joint_sin"][:, :num_joints],
        "joint_cos": extra["joint_cos"][:, :num_joints],
        "joint_pos": obs["agent"]["qpos"][:, :num_joints],
        "prev_action": extra["prev_action"][:, :num_joints],
        "keypoint_pose": extra["keypoint_pose"],
    }
    if "tcp_pose" in extra:
        out["tcp_pose"] = extra["tcp_pose"]
    return out


def keypoint_features(pose: torch.Tensor) -> torch.Tensor:
    """[B, 7] (p, wxyz) -> [B, 9]."""
    rot = quat_to_matrix(pose[:, 3:7])
    return torch.cat([pose[:, :3], rot[..., :, 0], rot[..., :, 1]], -1)


def relative_keypoint_features(keypoint_pose: torch.Tensor, tcp_pose: torch.Tensor) -> torch.Tensor:
    """[B, 7] keypoint and TCP poses (p, wxyz, same frame) -> [B, 9]: the keypoint's position in the
    TCP frame (scaled, clamped) and its rotation's first two columns minus the identity's, so that
    all nine are zero when the TCP is on the keypoint."""
    r_t = quat_to_matrix(tcp_pose[:, 3:7])
    r_k = quat_to_matrix(keypoint_pose[:, 3:7])
    dp = (r_t.transpose(-1, -2) @ (keypoint_pose[:, :3] - tcp_pose[:, :3])[..., None])[..., 0]
    r_rel = r_t.transpose(-1, -2) @ r_k
    eye = torch.eye(3, dtype=r_rel.dtype, device=r_rel.device)
    rot = torch.cat([r_rel[..., :, 0] - eye[:, 0], r_rel[..., :, 1] - eye[:, 1]], -1)
    return torch.cat([(dp * RELATIVE_POS_SCALE).clamp(-1, 1), rot * RELATIVE_ROT_SCALE], -1)


def _mlp(sizes, out_dim, act=nn.ELU, out_gain: float = 1.0) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), act()]
    last = nn.Linear(sizes[-1], out_dim)
    nn.init.orthogonal_(last.weight, out_gain)
    nn.init.zeros_(last.bias)
    return nn.Sequential(*layers, last)


class ActorCritic(nn.Module):
    def __init__(self, cfg: ActuatorConfig):
        super().__init__()
        self.cfg = cfg
        n, d = cfg.num_joints, cfg.embed_dim
        if cfg.arch == "transformer":
            self.keypoint_encoder = nn.Sequential(nn.Linear(KEYPOINT_FEATURE_DIM, d), nn.ELU(), nn.Linear(d, d))
            self.joint_encoder = nn.Sequential(nn.Linear(cfg.joint_feature_dim, d), nn.ELU(), nn.Linear(d, d))
            # token identity: which joint (or the keypoint) a token stands for
            self.token_embedding = nn.Parameter(torch.randn(1 + n, d) * 0.02)
            layer = nn.TransformerEncoderLayer(d, cfg.num_heads, cfg.ff_dim, dropout=0.0, activation=F.elu,
                                               batch_first=True, norm_first=True)
            self.trunk = nn.TransformerEncoder(layer, cfg.num_layers, enable_nested_tensor=False)
            self.trunk_norm = nn.LayerNorm(d)
            if cfg.relative_keypoint:
                self.relative_encoder = _mlp((KEYPOINT_FEATURE_DIM, d), d)
                nn.init.zeros_(self.relative_encoder[-1].weight)  # starts adding nothing (warm starts)
            head_in = d
        else:
            in_dim = KEYPOINT_FEATURE_DIM * (2 if cfg.relative_keypoint else 1) + n * cfg.joint_feature_dim
            self.mlp_trunk = _mlp((in_dim, *cfg.mlp_hidden[:-1]), cfg.mlp_hidden[-1])
            head_in = cfg.mlp_hidden[-1]
        self.actor = _mlp((head_in, *cfg.head_hidden), n, out_gain=0.01)
        self.critic = _mlp((head_in, *cfg.head_hidden), 1, out_gain=1.0)
        self.log_std = nn.Parameter(torch.full((n,), cfg.init_log_std))

    # ------------------------------------------------------------------ features
    def joint_features(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        """[B, n, f]: (sin, cos, prev action) or (q, prev action) per joint."""
        if self.cfg.joint_encoding == "trig":
            parts = (inputs["joint_sin"], inputs["joint_cos"], inputs["prev_action"])
        else:
            parts = (inputs["joint_pos"], inputs["prev_action"])
        return torch.stack(parts, -1)

    def noisy_inputs(self, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The inputs with the training noise added (the quaternions stay unit). PPO
        stores these, so that a rollout's log-probabilities and the update see the same inputs."""
        s = self.cfg.obs_noise_std
        if s <= 0:
            return inputs
        out = {k: v + torch.randn_like(v) * s for k, v in inputs.items()}
        for key in ("keypoint_pose", "tcp_pose"):
            if key in out:
                kp = out[key]
                out[key] = torch.cat([kp[:, :3], torch.nn.functional.normalize(kp[:, 3:7], dim=-1)], -1)
        return out

    def _noisy(self, x: torch.Tensor, noise: bool) -> torch.Tensor:
        if noise and self.cfg.obs_noise_std > 0:
            return x + torch.randn_like(x) * self.cfg.obs_noise_std
        return x

    def encode(self, inputs: dict[str, torch.Tensor], noise: bool = False) -> torch.Tensor:
        """Token outputs [B, 1 + n, d] (transformer) or the trunk features [B, h] (MLP)."""
        key = self._noisy(keypoint_features(inputs["keypoint_pose"].float()), noise)
        joints = self._noisy(self.joint_features(inputs).float(), noise)
        rel = None
        if self.cfg.relative_keypoint:
            if "tcp_pose" not in inputs:
                raise KeyError("this actuator has relative_keypoint=True: its inputs need 'tcp_pose' (p, wxyz) "
                               "in the keypoint's frame")
            rel = self._noisy(relative_keypoint_features(inputs["keypoint_pose"].float(),
                                                         inputs["tcp_pose"].float()), noise)
        if self.cfg.arch == "mlp":
            parts = [key] if rel is None else [key, rel]
            return self.mlp_trunk(torch.cat([*parts, joints.flatten(1)], -1))
        key_token = self.keypoint_encoder(key)
        if rel is not None:
            key_token = key_token + self.relative_encoder(rel)
        tokens = torch.cat([key_token[:, None], self.joint_encoder(joints)], 1)
        return self.trunk_norm(self.trunk(tokens + self.token_embedding))

    def heads(self, encoded: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Actor mean [B, n] and value [B] from the keypoint token's output (token 0)."""
        feat = encoded[:, 0] if self.cfg.arch == "transformer" else encoded
        return self.actor(feat), self.critic(feat)[:, 0]

    # ------------------------------------------------------------------ policy API
    def forward(self, inputs: dict[str, torch.Tensor], noise: bool = False):
        mean, value = self.heads(self.encode(inputs, noise))
        return mean, value

    def distribution(self, mean: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))

    @torch.no_grad()
    def act(self, inputs, deterministic: bool = False, noise: bool = False):
        """-> action [B, n] (unclipped sample), log-prob [B], value [B]."""
        mean, value = self(inputs, noise)
        if deterministic:
            return mean, torch.zeros_like(value), value
        dist = self.distribution(mean)
        a = dist.sample()
        return a, dist.log_prob(a).sum(-1), value

    def evaluate(self, inputs, actions: torch.Tensor, noise: bool = False):
        """-> log-prob [B], entropy [B], value [B] of given actions."""
        mean, value = self(inputs, noise)
        dist = self.distribution(mean)
        return dist.log_prob(actions).sum(-1), dist.entropy().sum(-1), value

    @torch.no_grad()
    def value(self, inputs) -> torch.Tensor:
        return self(inputs)[1]
