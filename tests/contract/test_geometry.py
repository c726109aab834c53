"""Geometry contract: tiles, footprints, and the read/write warps (acceptance A9)."""

import math

import numpy as np
import pytest

from nmp.contract.geometry import (
    BevSpec,
    GridSpec,
    Pose,
    TileKey,
    footprint_tiles,
    read_prior,
    tiles_in_bbox,
    write_prior,
)

GRID = GridSpec(resolution_m=0.3, tile_cells=32, channels=4)  # 9.6 m tiles: a 60 × 30 m footprint spans many
BEV = BevSpec()


def smooth_features(bev: BevSpec, channels: int) -> np.ndarray:
    """Features that vary smoothly in the ego frame, so bilinear resampling is nearly exact."""
    c = bev.cell_centres()
    return np.stack([np.sin(0.11 * c[..., 0] + k) + 0.04 * (k + 1) * c[..., 1] for k in range(channels)]).astype(
        np.float32
    )


def test_tile_of_point_and_negative_coordinates():
    assert GRID.tile_of_point(0.0, 0.0) == TileKey(0, 0)
    assert GRID.tile_of_point(-0.01, 9.59) == TileKey(-1, 0)
    assert GRID.tile_of_point(9.6, -9.6) == TileKey(1, -1)
    assert tiles_in_bbox(GRID, -1, -1, 1, 1) == [TileKey(-1, -1), TileKey(0, -1), TileKey(-1, 0), TileKey(0, 0)]


def test_bev_shape_is_the_default_60_by_30_m():
    assert BEV.shape == (100, 200)  # 30 m along y × 60 m along x at 0.3 m
    assert BEV.scaled(2).shape == (200, 400)  # the 0.15 m GT raster
    centres = BEV.cell_centres()
    assert centres[0, 0] == pytest.approx([-29.85, -14.85])  # row 0 at y_min, column 0 at x_min


def test_pose_from_matrix_roundtrip_and_validation():
    pose = Pose(12.0, -3.0, 0.4)
    again = Pose.from_matrix(pose.matrix())
    assert (again.x, again.y, again.yaw) == pytest.approx((12.0, -3.0, 0.4))
    pts = np.array([[1.0, 2.0], [-5.0, 0.5]])
    np.testing.assert_allclose(pose.global_to_ego(pose.ego_to_global(pts)), pts, atol=1e-12)
    with pytest.raises(ValueError, match="4x4"):
        Pose.from_matrix(np.eye(3))
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        Pose.from_matrix(bad)


@pytest.mark.parametrize("yaw_deg", [0.0, 17.0, 90.0, -135.0])
def test_write_then_read_returns_the_features(yaw_deg):
    pose = Pose(-4.3, -7.9, math.radians(yaw_deg))  # straddles negative tile coordinates
    feats = smooth_features(BEV, GRID.channels)
    tiles = write_prior(feats, pose, BEV, GRID, {})
    assert len(tiles) >= 4
    assert any(k.tx < 0 for k in tiles) and any(k.ty < 0 for k in tiles)
    back = read_prior(tiles, pose, BEV, GRID)
    # Interior cells: fp16 storage plus one bilinear round trip on smooth data.
    np.testing.assert_allclose(back[:, 1:-1, 1:-1], feats[:, 1:-1, 1:-1], atol=0.02)


def test_read_outside_stored_tiles_is_zero_and_write_keeps_other_cells():
    pose = Pose(100.0, 50.0, 0.3)
    assert not read_prior({}, pose, BEV, GRID).any()
    keys = footprint_tiles(pose, BEV, GRID, margin_m=0.0)
    bases = {k: np.full(GRID.tile_shape, 7.0, dtype=np.float16) for k in keys}
    out = write_prior(np.zeros((GRID.channels, *BEV.shape), np.float32), pose, BEV, GRID, bases)
    written = sum(int((t == 0).all(axis=0).sum()) for t in out.values())
    kept = sum(int((t == 7).all(axis=0).sum()) for t in out.values())
    assert written * 0.09 == pytest.approx(60 * 30, rel=0.02)
    assert kept > 0 and written + kept == len(out) * 32 * 32
    assert all((b == 7.0).all() for b in bases.values()), "the input tiles must not be modified"


def test_write_touches_only_the_footprint():
    pose = Pose(20.0, 20.0, math.radians(30))
    tiles = write_prior(np.ones((GRID.channels, *BEV.shape), np.float32), pose, BEV, GRID, {})
    for key, tile in tiles.items():
        written = tile[0] != 0
        i, j = np.nonzero(written)
        centres = np.stack([(key.tx * 32 + j + 0.5) * 0.3, (key.ty * 32 + i + 0.5) * 0.3], axis=-1)
        ego = pose.global_to_ego(centres)
        assert (np.abs(ego[:, 0]) <= 30).all() and (np.abs(ego[:, 1]) <= 15).all()
    area = sum(int((t[0] != 0).sum()) for t in tiles.values()) * 0.3 * 0.3
    assert area == pytest.approx(60 * 30, rel=0.02)  # no holes, nothing outside


def test_footprint_tiles_cover_every_read():
    pose = Pose(3.0, -2.0, 1.0)
    keys = set(footprint_tiles(pose, BEV, GRID))
    pts = pose.ego_to_global(BEV.cell_centres()).reshape(-1, 2)
    for x, y in pts[::97]:
        for dx in (-0.3, 0.3):
            for dy in (-0.3, 0.3):
                assert GRID.tile_of_point(x + dx, y + dy) in keys
