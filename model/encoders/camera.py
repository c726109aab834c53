"""Pinhole camera geometry for lifting image features to the ego BEV grid.

Conventions (contract.scene): camera x right, y down, z forward; ``intrinsics`` in pixels of the
*original* image of size ``(width, height)``; ``sensor2ego`` a rigid 4×4 transform (metres).
Pixel centres sit at integer coordinates (OpenCV), so pixel ``k`` covers ``[k - ½, k + ½)``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from einops import rearrange
from torch import Tensor

__all__ = ["ImageSize", "image_size_tensor", "project_to_image"]

ImageSize = tuple[int, int] | Sequence[int] | Tensor
"""``(width, height)`` in pixels shared by all cameras, or a ``B×N×2`` tensor per camera."""


def per_camera(module: Callable[[Tensor], Tensor], images: Tensor) -> Tensor:
    """Apply an image module to every camera: ``B×N×c×h×w`` → ``B×N×c'×h'×w'``."""
    out = module(rearrange(images, "b n c h w -> (b n) c h w"))
    return rearrange(out, "(b n) c h w -> b n c h w", b=images.shape[0])


def image_size_tensor(image_size: ImageSize | None, images: Tensor) -> Tensor:
    """``(width, height)`` of the images the intrinsics refer to, as a float ``B×N×2`` tensor.

    ``None`` means the intrinsics refer to ``images`` (``B×N×3×h×w``) as given.
    """
    b, n, _, h, w = images.shape
    if image_size is None:
        size = torch.tensor([w, h], dtype=torch.float32, device=images.device)
    else:
        size = torch.as_tensor(image_size, dtype=torch.float32, device=images.device)
    if size.shape[-1] != 2:
        raise ValueError(f"image_size must be (width, height), got shape {tuple(size.shape)}")
    return size.expand(b, n, 2)


def project_to_image(
    points: Tensor,
    intrinsics: Tensor,
    sensor2ego: Tensor,
    image_size: Tensor,
    *,
    min_depth_m: float = 0.1,
) -> tuple[Tensor, Tensor]:
    """Project ego-frame points into every camera.

    Args:
        points: ``P×3`` ego-frame points (metres).
        intrinsics: ``B×N×3×3`` in pixels of the original image.
        sensor2ego: ``B×N×4×4`` rigid camera-to-ego transforms.
        image_size: ``B×N×2`` original ``(width, height)`` in pixels.
        min_depth_m: points closer than this along the optical axis (or behind) are invalid.

    Returns:
        ``grid``: ``B×N×P×2`` image coordinates normalised to ``[-1, 1]`` as ``F.grid_sample`` expects
        with ``align_corners=False`` (so they hold for any resized copy of the image); invalid points
        are parked at ``-2`` (outside). ``valid``: ``B×N×P`` bool, in front of the camera and inside the image.
    """
    rot, trans = sensor2ego[..., :3, :3], sensor2ego[..., :3, 3]
    # ego → camera for a rigid transform: Rᵀ (p − t); avoids a general 4×4 inverse.
    offset = rearrange(points, "p i -> 1 1 p i") - rearrange(trans, "b n i -> b n 1 i")
    cam = torch.einsum("bnij,bnpi->bnpj", rot, offset)
    depth = cam[..., 2]
    pix = torch.einsum("bnij,bnpj->bnpi", intrinsics, cam)
    uv = pix[..., :2] / depth.clamp(min=min_depth_m).unsqueeze(-1)
    grid = (2.0 * uv + 1.0) / rearrange(image_size, "b n i -> b n 1 i") - 1.0
    valid = (depth > min_depth_m) & (grid.abs() <= 1.0).all(dim=-1)
    grid = torch.where(valid.unsqueeze(-1), grid, torch.full_like(grid, -2.0))
    return grid, valid
