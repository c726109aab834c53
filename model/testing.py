"""Synthetic inputs for tests and benchmarks (like ``zarr.testing``): a surround rig, random frames, tiny models.

Other packages' tests (client, fleet) can use :func:`tiny_config` for a model that runs in milliseconds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from nmp.contract.geometry import BevSpec
from nmp.model.nmp import NMPConfig

__all__ = [
    "TINY_BEV",
    "TINY_IMAGE_HW",
    "TINY_ORIGINAL_SIZE",
    "camera_to_ego",
    "random_frame",
    "surround_rig",
    "tiny_config",
]

TINY_BEV = BevSpec(x_range=(-6.0, 6.0), y_range=(-3.0, 3.0), resolution_m=0.3)
"""12 m × 6 m at 0.3 m: 20×40 cells, a whole number of 10×10 C2P windows."""
TINY_IMAGE_HW = (32, 88)
TINY_ORIGINAL_SIZE = (352, 128)
"""``(width, height)`` the tiny intrinsics refer to: images are 4× smaller, which exercises ``image_size``."""

# Camera axes (x right, y down, z forward) expressed in a forward-looking ego frame (x fwd, y left, z up).
_CAM_AXES_IN_EGO = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera_to_ego(yaw: float, position: Sequence[float]) -> Tensor:
    """``4×4`` sensor2ego of a level camera at ``position`` (metres) looking along ego heading ``yaw`` (radians)."""
    c, s = math.cos(yaw), math.sin(yaw)
    yaw_rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    m = torch.eye(4)
    m[:3, :3] = yaw_rot @ _CAM_AXES_IN_EGO
    m[:3, 3] = torch.as_tensor(position, dtype=torch.float32)
    return m


def surround_rig(
    image_size: tuple[int, int] = (1600, 900),
    *,
    yaws_deg: Sequence[float] = (0.0, -55.0, 55.0, 180.0, -110.0, 110.0),
    hfov_deg: float = 70.0,
    height_m: float = 1.5,
) -> tuple[Tensor, Tensor]:
    """A nuScenes-like ring of level cameras at ``height_m``.

    Returns ``N×3×3`` intrinsics (pixels of ``image_size = (w, h)``) and ``N×4×4`` sensor2ego.
    """
    w, h = image_size
    f = (w / 2) / math.tan(math.radians(hfov_deg) / 2)
    k = torch.tensor([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    poses = [camera_to_ego(math.radians(yaw), (0.0, 0.0, height_m)) for yaw in yaws_deg]
    return k.expand(len(poses), 3, 3).clone(), torch.stack(poses)


def random_frame(
    batch_size: int = 1,
    *,
    image_hw: tuple[int, int] = (128, 352),
    original_size: tuple[int, int] = (1600, 900),
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Random ``B×6×3×h×w`` images in ``[0, 1]`` with the :func:`surround_rig` calibration broadcast over ``B``."""
    intrinsics, sensor2ego = surround_rig(original_size)
    n = intrinsics.shape[0]
    images = torch.rand(batch_size, n, 3, *image_hw, generator=generator)
    return images, intrinsics.expand(batch_size, -1, -1, -1), sensor2ego.expand(batch_size, -1, -1, -1)


def tiny_config(preset: str = "nmp", **overrides: Any) -> NMPConfig:
    """A fusion preset at test sizes: :data:`TINY_BEV`, ``C = 16``, narrow backbone and decoder."""
    fields: dict[str, Any] = {
        "channels": 16,
        "bev": TINY_BEV,
        "c2p_dim": 16,
        "c2p_heads": 8,
        "decoder_channels": 8,
        "encoder_kwargs": {"image_channels": 8, "backbone_widths": (8, 8, 16)},
    }
    return NMPConfig.preset(preset, **{**fields, **overrides})
