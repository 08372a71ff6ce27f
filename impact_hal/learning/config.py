"""`ACTConfig`: the Imp-ACT model and optimisation hyper-parameters, validated on construction.

Defaults follow the Imp-ACT paper (section III-D: 50-step chunks, temporal ensembling 0.1,
18-D state, 11-D action whose last entry is `k_st`, wrist + back cameras at 480x640) and
LeRobot's ACT defaults for everything the paper leaves open (post-norm transformer, 4 encoder
layers, 1 decoder layer, latent 32, KL weight 10, AdamW lr 1e-5). This module imports no torch,
so a config can be read and checked anywhere.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from impact_hal.errors import ConfigError

__all__ = [
    "ACTION_GRIPPER",
    "ACTION_KST",
    "ACTION_POSITION",
    "ACTION_ROT6D",
    "BACKBONE_LAYERS",
    "CONFIG_TYPE",
    "PRESETS",
    "STATE_FLAG",
    "STATE_GRIPPER_CURRENT",
    "STATE_GRIPPER_POSITION",
    "STATE_POSITION",
    "STATE_ROT6D",
    "STATE_WRENCH",
    "ACTConfig",
]

CONFIG_TYPE = "imp_act"

# Layout of the 11-D action (paper III-D): equilibrium position, 6D orientation, gripper, k_st.
ACTION_POSITION = slice(0, 3)
ACTION_ROT6D = slice(3, 9)
ACTION_GRIPPER = 9
ACTION_KST = 10

# Layout of the 18-D state: TCP position, 6D orientation, gripper position, wrench, motor current, flag.
STATE_POSITION = slice(0, 3)
STATE_ROT6D = slice(3, 9)
STATE_GRIPPER_POSITION = 9
STATE_WRENCH = slice(10, 16)
STATE_GRIPPER_CURRENT = 16
STATE_FLAG = 17

# Named starting points. "paper" is the default (the Imp-ACT / LeRobot ACT architecture).
# "cpu_fast" is the same architecture made ~15x cheaper for CPU-only deployment at 50 Hz:
# frames downsampled 2x before a half-width ResNet-18, a 256-wide transformer. It is a different
# (smaller) model, trained with the same recipe; it cannot use ImageNet ResNet weights.
# Per query (2 cameras; `count_flops`, `bench/policy.py`): paper 17.9 GFLOP at 240x320 and
# 69.7 at 480x640, compute-bound at ~90 GFLOP/s on a 2-core AVX2 CPU (>= 200 / 770 ms);
# cpu_fast 1.14 GFLOP, ~27 ms there. A full-width ResNet-18 (the ImageNet-loadable one) on the
# same 120x160 frames is 3.2 GFLOP, ~56 ms: over a 40 ms budget on such a CPU.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu_fast": {"image_size": (120, 160), "backbone_width": 32, "dim_model": 256, "dim_feedforward": 1024},
}

# BasicBlock counts per stage of the supported ResNets.
BACKBONE_LAYERS: dict[str, tuple[int, int, int, int]] = {
    "resnet18": (2, 2, 2, 2),
    "resnet34": (3, 4, 6, 3),
}
BACKBONE_NORMS = ("auto", "batch", "frozen_batch")
ACTIVATIONS = ("relu", "gelu")


def _int(name: str, value: Any, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"ACTConfig.{name}: expected an int, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ConfigError(f"ACTConfig.{name}: must be {bound}, got {value}")
    return value


def _float(name: str, value: Any, low: float, *, strict: bool = False, high: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"ACTConfig.{name}: expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < low or (strict and v == low) or (high is not None and v >= high):
        rel = ">" if strict else ">="
        bound = f"{rel} {low}" + ("" if high is None else f" and < {high}")
        raise ConfigError(f"ACTConfig.{name}: must be finite and {bound}, got {value!r}")
    return v


@dataclass
class ACTConfig:
    """Hyper-parameters of Imp-ACT. Invalid values raise `ConfigError` (a `ValueError`).

    `n_action_steps` left as None resolves to 1 with temporal ensembling (the model is queried
    every tick) and to `chunk_size` without. `backbone_norm="auto"` resolves (see
    `resolved_backbone_norm`) to frozen BatchNorm with pretrained weights, trainable BatchNorm
    from scratch.
    """

    # action chunking and deployment
    chunk_size: int = 50
    n_action_steps: int | None = None
    temporal_ensemble_coeff: float | None = 0.1
    # features
    state_dim: int = 18
    action_dim: int = 11
    camera_names: tuple[str, ...] = ("wrist", "back")
    image_size: tuple[int, int] = (480, 640)  # (height, width) fed to the backbone
    state_key: str = "observation.state"
    action_key: str = "action"
    image_key_prefix: str = "observation.images."
    # vision backbone
    backbone: str = "resnet18"
    backbone_width: int = 64  # channels of the stem; 64 is the standard ResNet
    backbone_norm: str = "auto"
    pretrained_backbone: bool = False
    backbone_weights: str | None = None  # local torchvision-format state dict (.pth/.safetensors)
    # transformer
    pre_norm: bool = False
    dim_model: int = 512
    n_heads: int = 8
    dim_feedforward: int = 3200
    feedforward_activation: str = "relu"
    n_encoder_layers: int = 4
    n_decoder_layers: int = 1
    dropout: float = 0.1
    # CVAE
    use_vae: bool = True
    latent_dim: int = 32
    n_vae_encoder_layers: int = 4
    kl_weight: float = 10.0
    # optimisation (AdamW)
    lr: float = 1e-5
    lr_backbone: float = 1e-5
    weight_decay: float = 1e-4
    grad_clip_norm: float | None = 10.0

    def __post_init__(self) -> None:
        for name in (
            "state_key",
            "action_key",
            "image_key_prefix",
            "backbone",
            "backbone_norm",
            "feedforward_activation",
        ):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ConfigError(f"ACTConfig.{name}: expected a non-empty str, got {getattr(self, name)!r}")
        _int("chunk_size", self.chunk_size, 1)
        if self.temporal_ensemble_coeff is not None:
            self.temporal_ensemble_coeff = _float("temporal_ensemble_coeff", self.temporal_ensemble_coeff, -math.inf)
        if self.n_action_steps is None:
            self.n_action_steps = 1 if self.temporal_ensemble_coeff is not None else self.chunk_size
        _int("n_action_steps", self.n_action_steps, 1, self.chunk_size)
        if self.temporal_ensemble_coeff is not None and self.n_action_steps != 1:
            raise ConfigError(
                f"ACTConfig.n_action_steps: must be 1 with temporal ensembling (the model is queried every tick), "
                f"got {self.n_action_steps}; set temporal_ensemble_coeff=None to execute several steps per query"
            )
        _int("state_dim", self.state_dim, 1)
        _int("action_dim", self.action_dim, 1)
        names = self.camera_names
        if isinstance(names, str) or not isinstance(names, (list, tuple)):
            raise ConfigError(f"ACTConfig.camera_names: expected a list of names, got {names!r}")
        names = tuple(names)
        if not names or not all(isinstance(n, str) and n for n in names):
            raise ConfigError(f"ACTConfig.camera_names: expected at least one non-empty name, got {names!r}")
        if len(set(names)) != len(names):
            raise ConfigError(f"ACTConfig.camera_names: names must be unique, got {names!r}")
        self.camera_names = names
        size = self.image_size
        if not isinstance(size, (list, tuple)) or len(size) != 2:
            raise ConfigError(f"ACTConfig.image_size: expected (height, width), got {size!r}")
        self.image_size = (_int("image_size[0]", size[0], 32, 4096), _int("image_size[1]", size[1], 32, 4096))
        if self.backbone not in BACKBONE_LAYERS:
            raise ConfigError(
                f"ACTConfig.backbone: {self.backbone!r} unsupported; choose one of {list(BACKBONE_LAYERS)}"
            )
        _int("backbone_width", self.backbone_width, 1)
        if self.backbone_norm not in BACKBONE_NORMS:
            raise ConfigError(
                f"ACTConfig.backbone_norm: {self.backbone_norm!r} unknown; choose one of {BACKBONE_NORMS}"
            )
        if not isinstance(self.pretrained_backbone, bool):
            raise ConfigError(f"ACTConfig.pretrained_backbone: expected a bool, got {self.pretrained_backbone!r}")
        if self.pretrained_backbone and not self.backbone_weights:
            raise ConfigError(
                "ACTConfig.pretrained_backbone: nothing is downloaded; give backbone_weights, the path of a local "
                "torchvision-format ResNet state dict (.pth or .safetensors)"
            )
        if self.pretrained_backbone and self.backbone_width != 64:
            raise ConfigError("ACTConfig.backbone_width: pretrained ResNet weights need backbone_width=64")
        if self.backbone_weights is not None and not isinstance(self.backbone_weights, str):
            raise ConfigError(f"ACTConfig.backbone_weights: expected a path str or None, got {self.backbone_weights!r}")
        for name in ("pre_norm", "use_vae"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"ACTConfig.{name}: expected a bool, got {getattr(self, name)!r}")
        _int("dim_model", self.dim_model, 4)
        _int("n_heads", self.n_heads, 1)
        if self.dim_model % self.n_heads:
            raise ConfigError(f"ACTConfig.dim_model ({self.dim_model}) must be divisible by n_heads ({self.n_heads})")
        if self.dim_model % 4:
            raise ConfigError(
                f"ACTConfig.dim_model must be a multiple of 4 for the 2D sinusoidal embedding, got {self.dim_model}"
            )
        _int("dim_feedforward", self.dim_feedforward, 1)
        if self.feedforward_activation not in ACTIVATIONS:
            raise ConfigError(
                f"ACTConfig.feedforward_activation: {self.feedforward_activation!r} unknown; "
                f"choose one of {ACTIVATIONS}"
            )
        _int("n_encoder_layers", self.n_encoder_layers, 1)
        _int("n_decoder_layers", self.n_decoder_layers, 1)
        self.dropout = _float("dropout", self.dropout, 0.0, high=1.0)
        _int("latent_dim", self.latent_dim, 1)
        _int("n_vae_encoder_layers", self.n_vae_encoder_layers, 1)
        self.kl_weight = _float("kl_weight", self.kl_weight, 0.0)
        self.lr = _float("lr", self.lr, 0.0, strict=True)
        self.lr_backbone = _float("lr_backbone", self.lr_backbone, 0.0)
        self.weight_decay = _float("weight_decay", self.weight_decay, 0.0)
        if self.grad_clip_norm is not None:
            self.grad_clip_norm = _float("grad_clip_norm", self.grad_clip_norm, 0.0, strict=True)

    @classmethod
    def from_preset(cls, name: str, **overrides: Any) -> ACTConfig:
        """A named preset (see `PRESETS`: "paper", "cpu_fast") with some fields overridden."""
        if name not in PRESETS:
            raise ConfigError(f"ACTConfig.from_preset: unknown preset {name!r}; choose one of {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})

    @property
    def resolved_backbone_norm(self) -> str:
        """ "frozen_batch" with pretrained weights (keep ImageNet statistics, as ACT/DETR do); "batch"
        from scratch (a ResNet without normalisation trains poorly)."""
        if self.backbone_norm != "auto":
            return self.backbone_norm
        return "frozen_batch" if self.pretrained_backbone else "batch"

    @property
    def n_cameras(self) -> int:
        return len(self.camera_names)

    def image_key(self, camera: str) -> str:
        """LeRobot feature key of a camera, e.g. ``observation.images.wrist``."""
        return f"{self.image_key_prefix}{camera}"

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (tuples become lists), with a ``type`` tag."""
        out: dict[str, Any] = {"type": CONFIG_TYPE}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ACTConfig:
        """Inverse of `to_dict`; unknown keys or another ``type`` raise `ConfigError`."""
        if not isinstance(data, dict):
            raise ConfigError(f"ACTConfig.from_dict: expected a dict, got {type(data).__name__}")
        data = dict(data)
        kind = data.pop("type", CONFIG_TYPE)
        if kind != CONFIG_TYPE:
            raise ConfigError(f"ACTConfig.from_dict: config type {kind!r} is not {CONFIG_TYPE!r}")
        valid = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - valid)
        if unknown:
            raise ConfigError(f"ACTConfig.from_dict: unknown key(s) {unknown}; valid keys: {sorted(valid)}")
        for key in ("camera_names", "image_size"):
            if isinstance(data.get(key), list):
                data[key] = tuple(data[key])
        return cls(**data)

    def replace(self, **changes: Any) -> ACTConfig:
        """A validated copy with some fields changed (``n_action_steps`` re-resolves unless given)."""
        d = self.to_dict()
        if "n_action_steps" not in changes and ("temporal_ensemble_coeff" in changes or "chunk_size" in changes):
            d["n_action_steps"] = None
        d.update(changes)
        return ACTConfig.from_dict(d)
