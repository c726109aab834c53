"""Every picture the project writes uses the one class colour scheme (contract/palette.py) and has a legend.

Each writer renders a small case; the check finds each class colour, exactly, in the picture and in its
legend, and text in the legend.  The same writer with one class colour swapped for a wrong one must fail
the check, so the check would catch a writer that keeps a colour table of its own.  A source scan makes
sure no new picture writer appears without a test here.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from nmp.contract import palette
from nmp.contract.scene import CLASSES, load_gt, load_image, save_masks

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "straight-road"
# The scheme, pinned here: a change of colours is a decision, made in the palette and in this test together.
EXPECTED = {"divider": (230, 159, 0), "crossing": (86, 180, 233), "boundary": (0, 158, 115)}
WRONG = (255, 0, 255)


def _count(img: np.ndarray, colour: tuple[int, int, int]) -> int:
    return int((img[..., :3] == np.array(colour, dtype=np.uint8)).all(axis=-1).sum())


def assert_uses_palette(img: np.ndarray, legend: tuple[slice, slice] | None, *, min_px: int = 4) -> None:
    """Each class colour in ``img`` (at least ``min_px`` pixels) and in its ``legend`` region, which has text too.

    The picture is counted without its legend, so a legend in the right colours cannot hide a wrong picture.
    """
    picture = img.copy()
    if legend is not None:
        picture[legend] = 0
    for name, colour in EXPECTED.items():
        assert _count(picture, colour) >= min_px, f"{name}: colour {colour} not in the picture"
    if legend is not None:
        region = img[legend]
        for name, colour in EXPECTED.items():
            assert _count(region, colour) >= 10, f"{name}: colour {colour} not in the legend"
        classes = sum(_count(region, c) for c in EXPECTED.values())
        background = max(_count(region, tuple(int(v) for v in region[0, 0, :3])), 1)
        assert region.size // 3 - classes - background > 20, "the legend has swatches but no text"


def _masks(h: int = 40, w: int = 80) -> np.ndarray:
    m = np.zeros((3, h, w), dtype=bool)
    m[1, 5:35, 30:50] = True  # crossing
    m[0, 18:21, :] = True  # divider
    m[2, 2:4, :] = True  # boundary
    m[2, 36:38, :] = True
    return m


def _bottom(px: int) -> tuple[slice, slice]:
    return (slice(-px, None), slice(None))


# ---- the writers, each as (render to an RGB array, the legend region, how to inject a wrong colour) -------------


def frame_picture(tmp_path: Path) -> np.ndarray:
    from nmp.client.visualize import frame_picture

    raw = {name: np.full((32, 88, 3), 128, dtype=np.uint8) for row in _CAMERAS for name in row}
    prior = np.random.default_rng(0).normal(size=(8, 20, 40)).astype(np.float32)
    m = _masks()
    return np.asarray(frame_picture(raw, m.astype(np.float32), prior, m, title="t"))


def predictions_png(tmp_path: Path) -> np.ndarray:
    save_masks(tmp_path / "p.png", _masks())
    return load_image(tmp_path / "p.png")


def draw_gt(tmp_path: Path) -> np.ndarray:
    from nmp.sim.cli import main

    assert main(["draw-gt", str(EXAMPLE / "scene.json"), str(tmp_path / "gt.png"), "--frame", "5"]) == 0
    return load_image(tmp_path / "gt.png")


def draw_frame(tmp_path: Path) -> np.ndarray:
    import json

    from nmp.contract.scene import load_scene
    from nmp.maps.vector_gt import VectorGt
    from nmp.maps.vectors import to_geojson
    from nmp.maps.world import World
    from nmp.sim.cli import main

    frame = load_scene(EXAMPLE / "scene.json").scene.frames[5]
    elements = VectorGt(World.load(EXAMPLE / "world.json"))(frame.pose())
    (tmp_path / "v.geojson").write_text(json.dumps(to_geojson(elements, frame.pose())))
    scene = str(EXAMPLE / "scene.json")
    assert (
        main(["draw-frame", scene, str(tmp_path / "f.png"), "--frame", "5", "--vectors", str(tmp_path / "v.geojson")])
        == 0
    )
    return load_image(tmp_path / "f.png")


def draw_world(tmp_path: Path) -> np.ndarray:
    from nmp.maps.world import World
    from nmp.sim.draw import draw_world

    return load_image(draw_world(World.load(EXAMPLE / "world.json"), tmp_path / "w.png", size_px=1200))


_CAMERAS = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)


def _wrong_rgb(monkeypatch, module: str) -> None:
    """Swap the divider colour for ``WRONG`` where ``module`` reads the palette from."""
    wrong = {**palette.CLASS_RGB, "divider": WRONG}
    monkeypatch.setattr(f"{module}.CLASS_RGB", wrong)


def _wrong_hex(monkeypatch, module: str, name: str) -> None:
    monkeypatch.setattr(f"{module}.{name}", "#FF00FF")


WRITERS: dict[str, tuple[Callable[[Path], np.ndarray], tuple[slice, slice] | None, Callable]] = {
    # replay frames/*.png: the BEV panels and the legend strip at the bottom
    "client.visualize.frame_picture": (frame_picture, _bottom(16), lambda mp: _wrong_rgb(mp, "nmp.contract.palette")),
    # replay predictions/*.png: one pixel per cell, so the legend is the PNG's text chunk (checked below)
    "contract.scene.save_masks": (
        predictions_png,
        None,
        lambda mp: mp.setattr("nmp.contract.palette.CLASS_RGB", {**palette.CLASS_RGB, "divider": WRONG}),
    ),
    "nmp-sim draw-gt": (draw_gt, _bottom(16), lambda mp: _wrong_rgb(mp, "nmp.sim.viz")),
    "nmp-sim draw-frame --vectors": (draw_frame, _bottom(16), lambda mp: _wrong_rgb(mp, "nmp.sim.viz")),
    # the world map: matplotlib's legend in the upper right corner
    "sim.draw.draw_world": (
        draw_world,
        (slice(0, 145), slice(-195, None)),
        lambda mp: (_wrong_hex(mp, "nmp.sim.draw", "SOLID_DIVIDER"), _wrong_hex(mp, "nmp.sim.draw", "DASHED_DIVIDER")),
    ),
}


def test_the_pinned_scheme_is_the_palette() -> None:
    assert dict(palette.CLASS_RGB) == EXPECTED
    assert tuple(palette.CLASS_RGB) == CLASSES
    js = palette.palette_json()
    assert js["classes"] == list(CLASSES) and js["colours"]["crossing"] == "#56B4E9"
    assert all(f"--nmp-{c}: {palette.CLASS_HEX[c]};" in palette.palette_css() for c in CLASSES)


@pytest.mark.parametrize("writer", list(WRITERS))
def test_every_writer_uses_the_palette_and_has_a_legend(writer, tmp_path) -> None:
    render, legend, _ = WRITERS[writer]
    assert_uses_palette(render(tmp_path), legend)


@pytest.mark.parametrize("writer", list(WRITERS))
def test_a_wrong_colour_fails_the_check(writer, tmp_path, monkeypatch) -> None:
    render, legend, inject = WRITERS[writer]
    inject(monkeypatch)
    with pytest.raises(AssertionError, match="divider"):
        assert_uses_palette(render(tmp_path), legend)


def test_prediction_rasters_round_trip_and_carry_their_legend(tmp_path) -> None:
    m = np.random.default_rng(1).random((3, 30, 50)) > 0.6
    save_masks(tmp_path / "p.png", m)
    assert (load_gt(tmp_path / "p.png") == m).all()
    with Image.open(tmp_path / "p.png") as im:
        assert all(f"{c} {palette.CLASS_HEX[c]}" in im.info["legend"] for c in CLASSES)


def test_the_frame_picture_names_its_cameras(tmp_path) -> None:
    img = frame_picture(tmp_path)
    for r in range(2):
        for c in range(3):
            label = img[18 + r * 32 + 1 : 18 + r * 32 + 12, c * 88 + 2 : c * 88 + 40]
            bright = int((label.min(axis=-1) > 180).sum())  # the name, white (anti-aliased) on a black box
            assert bright > 5 and _count(label, (0, 0, 0)) > 5, (r, c)


# Files that write pictures (PIL .save of an image, matplotlib savefig) and why each is covered or exempt.
COVERED = {
    "client/visualize.py": "frame_picture (saved by client/replay.py)",
    "client/replay.py": "saves frame_picture and save_masks",
    "contract/scene.py": "save_masks above; save_gt writes the RGB-channel GT data format of docs/scene-format.md",
    "contract/palette.py": "the legend itself",
    "sim/cli.py": "draw-gt, draw-frame",
    "sim/viz.py": "camera_grid, draw_on_cameras, gt_image",
    "sim/draw.py": "draw_world",
    "client/export.py": "the exported map's raster tiles (tests/client/test_export.py)",
}
EXEMPT = {
    "sim/render.py": "camera images (no classes)",
    "sim/texture.py": "road textures for the renderer",
    "sim/dataset.py": "camera JPEGs of a dataset; its GT through save_gt (data)",
    "interop/nuscenes/exporter.py": "camera images in nuScenes layout",
    "training/report.py": "bar and line charts of methods (no map classes), each with its matplotlib legend",
}
_WRITES = re.compile(r"savefig\(|Image\.fromarray\(.*\)\.save\(|\bim(g)?\.save\(|\bcanvas\.save\(")


def test_no_picture_writer_goes_unchecked() -> None:
    folders = ("contract", "maps", "model", "client", "sim", "evaluation", "training", "interop")
    found = set()
    for folder in folders:
        for path in (REPO / folder).rglob("*.py"):
            if _WRITES.search(path.read_text()):
                found.add(path.relative_to(REPO).as_posix())
    unknown = found - set(COVERED) - set(EXEMPT)
    assert not unknown, f"picture writers with no palette test here: {sorted(unknown)}"
