"""Deployment: `ImpACTPolicy` (checkpoint -> action every tick) and `action_to_target`.

At 50 Hz with temporal ensembling (paper III-D) the model is queried every tick; each query
predicts a 50-step chunk, which `TemporalEnsembler` folds into the running per-step averages.
Actions leave the policy in their original units (positions in m, k_st in N/m); the
11-D action becomes an `ImpedanceTarget` by `action_to_target`: the 6D orientation is decoded by
Gram-Schmidt (`impact_hal.geometry.quat_from_rot6d`) and k_st is clamped to [k_min, k_max].
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from impact_hal import geometry
from impact_hal.learning.checkpoint import load_checkpoint
from impact_hal.learning.config import ACTION_GRIPPER, ACTION_KST, ACTION_POSITION, ACTION_ROT6D, ACTConfig
from impact_hal.learning.data import images_to_tensor
from impact_hal.learning.ensemble import TemporalEnsembler
from impact_hal.learning.model import ImpACT
from impact_hal.learning.normalize import Normalizer
from impact_hal.types import GripperCommand, ImpedanceTarget, Pose, Twist

__all__ = ["K_MAX", "K_MIN", "ImpACTPolicy", "action_to_target"]

K_MIN = 200.0  # N/m, the paper's k_min
K_MAX = 1000.0  # N/m, the paper's k_max


def action_to_target(
    action: np.ndarray,
    *,
    stamp: float = 0.0,
    k_min: float = K_MIN,
    k_max: float = K_MAX,
    gripper_max_width: float = 0.08,
    gripper_speed: float = 0.1,
    gripper_force: float = 40.0,
) -> ImpedanceTarget:
    """11-D action (position 3, rot6d 6, gripper width 1, k_st 1; original units) -> `ImpedanceTarget`
    with the pose (quaternion by Gram-Schmidt), a gripper command clipped to [0, max width] and
    `k_st` clamped to [k_min, k_max]. Raises ValueError on a non-finite or degenerate action."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (11,):
        raise ValueError(f"action_to_target: expected an 11-D action, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action_to_target: action contains NaN or inf: {a!r}")
    if not 0.0 < k_min <= k_max:
        raise ValueError(f"action_to_target: need 0 < k_min <= k_max, got {k_min}, {k_max}")
    quat = geometry.quat_from_rot6d(a[ACTION_ROT6D])
    width = float(np.clip(a[ACTION_GRIPPER], 0.0, gripper_max_width))
    return ImpedanceTarget(
        pose=Pose(a[ACTION_POSITION], quat),
        stamp=stamp,
        twist=Twist(),
        gripper=GripperCommand(width=width, speed=gripper_speed, force=gripper_force),
        k_st=float(np.clip(a[ACTION_KST], k_min, k_max)),
    )


class ImpACTPolicy:
    """A trained Imp-ACT ready to run: `reset()` at episode start, then `select_action` every tick."""

    def __init__(
        self,
        model: ImpACT,
        normalizer: Normalizer,
        device: str | torch.device = "cpu",
        *,
        k_min: float = K_MIN,
        k_max: float = K_MAX,
    ) -> None:
        self.device = torch.device(device)
        self.model = model.to(self.device).prepare_for_inference()
        self.normalizer = normalizer
        self.k_min, self.k_max = float(k_min), float(k_max)
        cfg = self.config
        self._ensembler = (
            TemporalEnsembler(cfg.temporal_ensemble_coeff, cfg.chunk_size, cfg.action_dim)
            if cfg.temporal_ensemble_coeff is not None
            else None
        )
        self._queue: deque[np.ndarray] = deque()

    @classmethod
    def load(
        cls,
        checkpoint_dir: str | Path,
        device: str | torch.device | None = None,
        *,
        k_min: float = K_MIN,
        k_max: float = K_MAX,
    ) -> ImpACTPolicy:
        """From a checkpoint directory (or a training output directory: its latest checkpoint);
        `device` defaults to CUDA when available."""
        dev = (
            torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
        )
        ck = load_checkpoint(checkpoint_dir, device="cpu")
        return cls(ck.model, ck.normalizer, dev, k_min=k_min, k_max=k_max)

    @property
    def config(self) -> ACTConfig:
        return self.model.config

    def reset(self) -> None:
        """Drop the pending predictions (call at every episode start)."""
        if self._ensembler is not None:
            self._ensembler.reset()
        self._queue.clear()

    @torch.inference_mode()
    def predict_chunk(self, images: Mapping[str, np.ndarray], state: np.ndarray) -> np.ndarray:
        """One model query: (chunk_size, action_dim) actions in original units (float64).

        `images`: camera name -> (H, W, 3) uint8 (resized to the config's image size if needed);
        `state`: (state_dim,) in original units.
        """
        cfg = self.config
        s = np.asarray(state, dtype=np.float64)
        if s.shape != (cfg.state_dim,) or not np.all(np.isfinite(s)):
            raise ValueError(f"state: expected {cfg.state_dim} finite numbers, got shape {s.shape}")
        img = self._frames(images)[None].to(self.device)
        st = torch.from_numpy(self.normalizer.normalize(cfg.state_key, s).astype(np.float32))[None].to(self.device)
        chunk = self.model(img, st).actions[0].double().cpu().numpy()
        return self.normalizer.unnormalize(cfg.action_key, chunk)

    def _frames(self, images: Mapping[str, np.ndarray]) -> torch.Tensor:
        """(N_cam, 3, h, w) uint8 in camera order. Frames already at the config's size are stacked
        once and returned as a channels-last view (the fused backbone's layout, so nothing else is
        copied); others are resized exactly as in training (`images_to_tensor`)."""
        cfg = self.config
        frames = [images.get(name) for name in cfg.camera_names]
        if all(isinstance(f, np.ndarray) and f.dtype == np.uint8 and f.shape == (*cfg.image_size, 3) for f in frames):
            return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)  # type: ignore[arg-type]
        return images_to_tensor(images, cfg.camera_names, cfg.image_size)  # resizes; raises on bad input

    def select_action(self, images: Mapping[str, np.ndarray], state: np.ndarray) -> np.ndarray:
        """The action (action_dim,) to execute now, original units: temporally ensembled when the
        config enables it (a query every call), else the next of `n_action_steps` queued actions."""
        if self._ensembler is not None:
            return self._ensembler.update(self.predict_chunk(images, state))
        if not self._queue:
            self._queue.extend(self.predict_chunk(images, state)[: self.config.n_action_steps])
        return self._queue.popleft()

    def select_target(self, images: Mapping[str, np.ndarray], state: np.ndarray, stamp: float) -> ImpedanceTarget:
        """`select_action` decoded into an `ImpedanceTarget` (k_st clamped to [k_min, k_max])."""
        return action_to_target(self.select_action(images, state), stamp=stamp, k_min=self.k_min, k_max=self.k_max)
