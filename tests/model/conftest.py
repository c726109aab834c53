"""Fixtures for model tests; the tiny sizes live in ``model.testing`` (shared with other packages' tests)."""

from __future__ import annotations

import pytest
import torch

from nmp.model.testing import TINY_IMAGE_HW, TINY_ORIGINAL_SIZE, random_frame


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.fixture
def frame() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(images B×6×3×32×88, intrinsics B×6×3×3, sensor2ego B×6×4×4)`` with ``B = 2``."""
    return random_frame(
        2, image_hw=TINY_IMAGE_HW, original_size=TINY_ORIGINAL_SIZE, generator=torch.Generator().manual_seed(1)
    )
