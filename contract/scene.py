"""The scene format (``scene.json``): one recorded drive, what the client replays (docs/scene-format.md).

Paths inside a scene are relative to the scene file's folder.  Ground truth, when present, is a
PNG per frame in the BEV convention of :mod:`contract.geometry` at the GT resolution (0.15 m
by default): channel 0 (R) divider, 1 (G) crossing, 2 (B) boundary; non-zero = on; image row
``u`` is ego *y* ascending (so the PNG shows the car's right side at the top).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from PIL import Image
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

from nmp.contract.geometry import BevSpec, Pose

CLASSES = ("divider", "crossing", "boundary")
WEATHERS = ("clear", "rain", "night", "night-rain")
SCENE_VERSION = "1"


class SceneError(ValueError):
    """A scene file that cannot be replayed; the message names the file and the field."""


def _matrix(rows: int, cols: int):
    def check(m: list[list[float]]) -> list[list[float]]:
        shape = (len(m), *{len(r) for r in m})
        if shape != (rows, cols):
            raise ValueError(f"must be a {rows}x{cols} matrix, got rows of lengths {[len(r) for r in m]}")
        if not all(math.isfinite(v) for r in m for v in r):
            raise ValueError("contains NaN or Inf")
        return m

    return AfterValidator(check)


Matrix3 = Annotated[list[list[float]], _matrix(3, 3)]
Matrix4 = Annotated[list[list[float]], _matrix(4, 4)]


class Camera(BaseModel):
    """A camera's calibration: pinhole ``intrinsics`` (pixels), ``sensor2ego`` (camera x right, y down, z forward)."""

    model_config = ConfigDict(extra="forbid")
    name: str
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    intrinsics: Matrix3
    sensor2ego: Matrix4


class Frame(BaseModel):
    model_config = ConfigDict(extra="forbid")
    timestamp: float = Field(description="seconds (any fixed epoch); increasing within a scene")
    ego2global: Matrix4
    weather: Literal["clear", "rain", "night", "night-rain"] = "clear"
    images: dict[str, str] = Field(description="camera name → image path")
    gt: str | None = Field(None, description="GT raster PNG path (optional)")
    changed: str | None = Field(
        None,
        description="PNG of the GT cells a change of the world altered, per class as in gt (simulated scenes "
        "of a changing world, sim/changes.py; optional)",
    )

    def pose(self) -> Pose:
        return Pose.from_matrix(self.ego2global)


class Scene(BaseModel):
    model_config = ConfigDict(extra="forbid")
    version: Literal["1"] = SCENE_VERSION
    scene_id: str
    map_id: str = Field(pattern=r"^[a-z0-9][a-z0-9._-]{0,63}$")
    cameras: list[Camera] = Field(min_length=1)
    frames: list[Frame] = Field(min_length=1)
    gt_resolution_m: float = Field(0.15, gt=0)
    bev_x_range: tuple[float, float] = (-30.0, 30.0)
    bev_y_range: tuple[float, float] = (-15.0, 15.0)
    synthetic: bool = Field(False, description="rendered by a simulator rather than recorded")

    @model_validator(mode="after")
    def _frames_match_cameras(self) -> Scene:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        for k, frame in enumerate(self.frames):
            missing = set(names) - set(frame.images)
            if missing:
                raise ValueError(f"frames[{k}].images lacks cameras {sorted(missing)}")
        return self

    def gt_bev(self) -> BevSpec:
        return BevSpec(self.bev_x_range, self.bev_y_range, self.gt_resolution_m)


class LoadedScene(BaseModel):
    """A validated scene together with the folder its relative paths resolve against."""

    scene: Scene
    root: Path

    def image_path(self, frame: Frame, camera: str) -> Path:
        return self.root / frame.images[camera]

    def gt_path(self, frame: Frame) -> Path | None:
        return None if frame.gt is None else self.root / frame.gt

    def changed_path(self, frame: Frame) -> Path | None:
        return None if frame.changed is None else self.root / frame.changed


def _loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def load_scene(path: str | Path, *, check_files: bool = True) -> LoadedScene:
    """Read and validate ``scene.json``; raise :class:`SceneError` naming the file and the field."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SceneError(f"{path}: cannot read scene file: {exc.strerror}") from exc
    try:
        scene = Scene.model_validate_json(text)
    except ValidationError as exc:
        first = exc.errors()[0]
        more = f" (and {exc.error_count() - 1} more problems)" if exc.error_count() > 1 else ""
        raise SceneError(f"{path}: field {_loc(first['loc']) or '<root>'}: {first['msg']}{more}") from None
    loaded = LoadedScene(scene=scene, root=path.parent)
    if check_files:
        for k, frame in enumerate(scene.frames):
            for cam, rel in frame.images.items():
                if not (loaded.root / rel).is_file():
                    raise SceneError(
                        f"{path}: field frames[{k}].images.{cam}: image file not found: {loaded.root / rel}"
                    )
            for name in ("gt", "changed"):
                rel = getattr(frame, name)
                if rel is not None and not (loaded.root / rel).is_file():
                    raise SceneError(f"{path}: field frames[{k}].{name}: file not found: {loaded.root / rel}")
    return loaded


def load_image(path: Path) -> np.ndarray:
    """An RGB image as ``H × W × 3`` uint8."""
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def save_gt(path: Path, gt: np.ndarray) -> None:
    """``3 × H × W`` boolean masks (divider, crossing, boundary) → PNG."""
    rgb = (np.moveaxis(np.asarray(gt, dtype=bool), 0, -1) * 255).astype(np.uint8)
    Image.fromarray(rgb, mode="RGB").save(path, optimize=True)


def save_masks(path: Path, masks: np.ndarray, *, legend: str | None = None) -> None:
    """``3 × H × W`` boolean masks → a palette PNG a person can look at and :func:`load_gt` reads back.

    Each pixel's index is a bit mask (bit k = ``CLASSES[k]`` on), its palette colour the project's
    class colour (:mod:`contract.palette`).  The raster stays one pixel per cell, so its legend
    goes into a PNG text chunk (``legend``), not into pixels.
    """
    from PIL import PngImagePlugin

    from nmp.contract.palette import CLASS_HEX, mask_palette  # the palette module imports CLASSES from here

    m = np.asarray(masks, dtype=bool)
    index = sum((m[k].astype(np.uint8) << k) for k in range(len(CLASSES))).astype(np.uint8)
    im = Image.frombytes("P", (index.shape[1], index.shape[0]), np.ascontiguousarray(index).tobytes())
    im.putpalette(mask_palette())
    info = PngImagePlugin.PngInfo()
    info.add_text("legend", legend or ", ".join(f"{c} {h}" for c, h in CLASS_HEX.items()))
    info.add_text("encoding", "pixel index = class bit mask: 1 divider, 2 crossing, 4 boundary")
    im.save(path, optimize=True, pnginfo=info)


def load_gt(path: Path) -> np.ndarray:
    """PNG → ``3 × H × W`` boolean masks (divider, crossing, boundary): an RGB GT raster or a :func:`save_masks` one."""
    with Image.open(path) as im:
        if im.mode == "P":
            index = np.asarray(im)
            return np.stack([(index >> k) & 1 == 1 for k in range(len(CLASSES))])
    return np.moveaxis(load_image(path) > 127, -1, 0)
