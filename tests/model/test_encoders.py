from __future__ import annotations

import pytest
import torch

from nmp.contract.geometry import BevSpec
from nmp.model.encoders import BevEncoder, GeometricEncoder, available_encoders, build_encoder
from nmp.model.encoders.camera import image_size_tensor, project_to_image
from nmp.model.testing import TINY_BEV, TINY_IMAGE_HW, TINY_ORIGINAL_SIZE, camera_to_ego, surround_rig


def _front_camera(image_size: tuple[int, int] = TINY_ORIGINAL_SIZE) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    intrinsics, sensor2ego = surround_rig(image_size, yaws_deg=(0.0,))
    return intrinsics[None], sensor2ego[None], torch.tensor(image_size, dtype=torch.float32).expand(1, 1, 2)


def test_registry_builds_geometric_and_rejects_unknown() -> None:
    assert "geometric" in available_encoders()
    encoder = build_encoder("geometric", bev=TINY_BEV, out_channels=8, image_channels=8)
    assert isinstance(encoder, GeometricEncoder) and isinstance(encoder, BevEncoder)
    assert encoder.out_channels == 8 and encoder.bev == TINY_BEV
    with pytest.raises(ValueError, match="unknown encoder"):
        build_encoder("nope", bev=TINY_BEV, out_channels=8)


@pytest.mark.parametrize("stride,heights", [(4, (0.0,)), (8, (0.0, 0.5))])
def test_geometric_output_shape_and_finite(frame, stride: int, heights: tuple[float, ...]) -> None:
    images, intrinsics, sensor2ego = frame
    encoder = GeometricEncoder(bev=TINY_BEV, out_channels=12, image_channels=8, stride=stride, heights=heights)
    out = encoder(images, intrinsics, sensor2ego, image_size=TINY_ORIGINAL_SIZE)
    assert out.shape == (2, 12, *TINY_BEV.shape)
    assert torch.isfinite(out).all()


def test_geometric_lift_scale_samples_finer_and_outputs_the_coarse_grid(frame) -> None:
    images, intrinsics, sensor2ego = frame
    coarse = BevSpec(TINY_BEV.x_range, TINY_BEV.y_range, 2 * TINY_BEV.resolution_m)
    encoder = GeometricEncoder(bev=coarse, out_channels=6, image_channels=8, stride=8, lift_scale=2)
    assert encoder.points.shape[0] == TINY_BEV.height * TINY_BEV.width  # 2×2 samples per coarse cell
    out = encoder(images, intrinsics, sensor2ego, image_size=TINY_ORIGINAL_SIZE)
    assert out.shape == (2, 6, *coarse.shape)
    with pytest.raises(ValueError, match="lift_scale"):
        GeometricEncoder(bev=coarse, out_channels=6, lift_scale=0)


def test_point_straight_ahead_projects_to_centre_column_and_point_behind_is_invalid() -> None:
    intrinsics, sensor2ego, size = _front_camera()
    points = torch.tensor([[10.0, 0.0, 0.0], [10.0, 0.0, 1.5], [-10.0, 0.0, 0.0], [10.0, 30.0, 0.0]])
    grid, valid = project_to_image(points, intrinsics, sensor2ego, size)
    assert valid[0, 0].tolist() == [True, True, False, False]  # ahead, ahead at camera height, behind, outside FOV
    assert grid[0, 0, 0, 0].item() == pytest.approx(0.0, abs=1e-6)  # centre column
    assert grid[0, 0, 0, 1].item() > 0  # the ground ahead is below the image centre (y down)
    assert grid[0, 0, 1].abs().max().item() == pytest.approx(0.0, abs=1e-6)  # the horizon point is the centre


def test_projection_rotates_with_the_camera() -> None:
    # A camera looking left (yaw +90°) sees a point on the ego +y axis at its centre column.
    k, _ = surround_rig(TINY_ORIGINAL_SIZE, yaws_deg=(0.0,))
    sensor2ego = camera_to_ego(torch.pi / 2, (0.0, 0.0, 1.5))
    size = torch.tensor(TINY_ORIGINAL_SIZE, dtype=torch.float32).expand(1, 1, 2)
    grid, valid = project_to_image(torch.tensor([[0.0, 8.0, 0.0]]), k[None], sensor2ego[None, None], size)
    assert valid.item() and grid[0, 0, 0, 0].item() == pytest.approx(0.0, abs=1e-6)


def test_lift_samples_the_centre_column_ahead_and_nothing_behind() -> None:
    # 21 rows so that one row of cell centres lies exactly on the ego x axis (y = 0); long enough in x
    # that the ground comes into the front camera's view (from ~6 m at 14° half vertical FOV, 1.5 m high).
    bev = BevSpec(x_range=(-15.0, 15.0), y_range=(-3.15, 3.15), resolution_m=0.3)
    encoder = GeometricEncoder(bev=bev, out_channels=4, image_channels=1)
    intrinsics, sensor2ego, size = _front_camera()
    h, w = TINY_IMAGE_HW  # resized feature map: the normalised coordinates must still line up
    column_coordinate = ((torch.arange(w) + 0.5) / w * 2 - 1).expand(h, w)  # pixel-centre x in [-1, 1]
    lifted = encoder.lift(column_coordinate.reshape(1, 1, 1, h, w), intrinsics, sensor2ego, size)
    feature, validity = lifted[0, 0], lifted[0, 1]  # H×W each
    centre_row = bev.height // 2
    ahead = bev.width // 2 + 33  # x = 10.05 m
    assert validity[centre_row, ahead] == 1
    assert feature[centre_row, ahead].item() == pytest.approx(0.0, abs=1e-5)
    assert validity[:, : bev.width // 2].sum() == 0  # behind the front camera: no camera sees it
    assert feature[:, : bev.width // 2].abs().sum() == 0


def test_image_size_defaults_to_the_images() -> None:
    images = torch.zeros(2, 3, 3, 16, 40)
    assert image_size_tensor(None, images).tolist() == [[[40.0, 16.0]] * 3] * 2
    assert image_size_tensor((1600, 900), images).shape == (2, 3, 2)
