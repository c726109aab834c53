"""The frozen model as the vehicle uses it: numpy in, numpy out, no gradients, one frame at a time."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from nmp.client.errors import ReplayError
from nmp.contract.geometry import BevSpec, GridSpec
from nmp.contract.scene import Frame, LoadedScene, load_image
from nmp.model import NMPModel
from nmp.model.checkpoints import default_model, model_digest


@dataclass(frozen=True)
class CameraBatch:
    """One frame's surround images and calibrations, batched for the model (B = 1)."""

    images: torch.Tensor  # 1 × N × 3 × h × w, float in [0, 1]
    intrinsics: torch.Tensor  # 1 × N × 3 × 3, pixels
    sensor2ego: torch.Tensor  # 1 × N × 4 × 4
    image_size: torch.Tensor  # 1 × N × 2: (width, height) the intrinsics refer to
    raw: dict[str, np.ndarray]  # camera name → h × w × 3 uint8, for pictures

    @classmethod
    def from_frame(cls, loaded: LoadedScene, frame: Frame) -> CameraBatch:
        cams = loaded.scene.cameras
        raw = {c.name: load_image(loaded.image_path(frame, c.name)) for c in cams}
        images = np.stack([raw[c.name] for c in cams]).astype(np.float32) / 255.0
        return cls(
            images=torch.from_numpy(images).permute(0, 3, 1, 2).unsqueeze(0),
            intrinsics=torch.tensor([c.intrinsics for c in cams], dtype=torch.float32).unsqueeze(0),
            sensor2ego=torch.tensor([c.sensor2ego for c in cams], dtype=torch.float32).unsqueeze(0),
            image_size=torch.tensor([[c.width, c.height] for c in cams], dtype=torch.float32).unsqueeze(0),
            raw=raw,
        )


class FrozenModel:
    """Wraps an :class:`NMPModel` in eval mode for inference.

    ``trained`` is False when the weights are a fresh initialisation; every user-facing output says so.
    """

    def __init__(self, model: NMPModel, *, trained: bool, description: str = "") -> None:
        self.net = model.eval()
        for p in self.net.parameters():
            p.requires_grad_(False)
        self.trained = trained
        self.description = description
        self.model_id = model_digest(self.net)  # the map layers this model reads and writes carry it

    @property
    def bev(self) -> BevSpec:
        return self.net.config.bev

    @property
    def channels(self) -> int:
        """Channels of a prior tile cell: the features, and the evidence channel of a confidence model."""
        return self.net.prior_shape[0]

    def grid(self, tile_cells: int = 128) -> GridSpec:
        return GridSpec(self.bev.resolution_m, tile_cells, self.channels)

    @torch.inference_mode()
    def encode(self, cams: CameraBatch) -> np.ndarray:
        """Images → BEV features ``o``: C × H × W float32."""
        return self.net.encode(cams.images, cams.intrinsics, cams.sensor2ego, image_size=cams.image_size)[0].numpy()

    @torch.inference_mode()
    def fuse(self, current: np.ndarray, prior: np.ndarray) -> np.ndarray:
        """``(o, p_{t-1})`` → ``p_t``, each C × H × W float32."""
        out = self.net.fuse(torch.from_numpy(current)[None], torch.from_numpy(prior)[None])
        return out.prior_next[0].numpy()

    @torch.inference_mode()
    def step(self, current: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(o, p_{t-1})`` → ``(p_t, class probabilities 3 × sH × sW)`` (s = the config's gt_scale)."""
        out = self.net.step(torch.from_numpy(current)[None], torch.from_numpy(prior)[None])
        return out.prior_next[0].numpy(), torch.sigmoid(out.logits)[0].numpy()

    def run(self, cams: CameraBatch, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One frame: ``(o, p_t, probabilities)``."""
        current = self.encode(cams)
        updated, probs = self.step(current, prior)
        return current, updated, probs


def load_frozen_model(checkpoint: Path | None = None) -> FrozenModel:
    """The shipped checkpoint (or ``checkpoint``); fresh untrained weights when none is shipped."""
    if checkpoint is not None and not Path(checkpoint).is_file():
        raise ReplayError(f"checkpoint not found: {checkpoint}")
    loaded = default_model(path=checkpoint)
    return FrozenModel(loaded.model, trained=loaded.meta.trained, description=loaded.meta.description)
