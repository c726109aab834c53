"""A project dataset folder (``nmp-sim dataset`` layout) → a nuScenes v1.0 dataroot with map expansion.

What the official devkit (``NuScenes`` + ``NuScenesMap``) loads and the tools built on it read::

    OUT/
      <version>/*.json              the 13 tables NuScenes loads (annotation tables empty: no 3D boxes)
      <version>/splits.json         the dataset's split as devkit custom splits: nmp_train, nmp_test_prior,
                                    nmp_test, and nmp_area_<id> per area (get_scenes_of_split reads them)
      samples/CAM_*/<scene>__<CAM>__<µs>.jpg   the camera images (hard links where possible, else copies)
      maps/<token>.png              the drivable-area mask at 0.1 m (the devkit's MapMask)
      maps/expansion/<location>.json   the vector map (mapexp.expansion_from_world)

Each traversal is a nuScenes scene with its own log (one drive, one log), each keyframe a sample
with one ``sample_data`` per camera; every camera of a frame carries the frame's ego pose (the
simulator renders the six cameras at one instant).  There is no lidar, radar or annotation.
``NuScenesMap`` accepts only the four nuScenes city names, so the world is written under
``location`` (default ``boston-seaport``), which becomes the map id when the export is imported.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw
from tqdm import tqdm

from nmp.contract.scene import load_scene
from nmp.interop.nuscenes.importer import SYNTHETIC_VEHICLE
from nmp.interop.nuscenes.mapexp import expansion_from_world
from nmp.interop.nuscenes.tables import matrix_quaternion
from nmp.maps.world import World

__all__ = ["LOCATIONS", "MASK_RESOLUTION_M", "export_nuscenes", "weather_description"]

LOCATIONS = ("boston-seaport", "singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown")
"""The map names ``NuScenesMap`` accepts."""
MASK_RESOLUTION_M = 0.1  # what the devkit's MapMask assumes

_DESCRIPTIONS = {"clear": "Clear", "rain": "Rain", "night": "Night", "night-rain": "Night, rain"}


def weather_description(weather: str) -> str:
    """A scene description the importer's :func:`~interop.nuscenes.importer.weather_of` reads back."""
    return _DESCRIPTIONS[weather]


def _token(*parts: object) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def _place(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.unlink(missing_ok=True)
    try:
        os.link(src, dst)
    except OSError:  # another file system, or links not allowed
        shutil.copyfile(src, dst)


def _mask(world: World, canvas: tuple[float, float], path: Path) -> None:
    """The road surface as a 1-bit PNG at 0.1 m, row 0 at the canvas top (the devkit's orientation)."""
    w, h = (max(1, round(c / MASK_RESOLUTION_M)) for c in canvas)
    im = Image.new("1", (w, h), 0)
    draw = ImageDraw.Draw(im)
    for poly in world.road_surface:
        if len(poly) >= 3:
            px = np.column_stack([poly[:, 0] / MASK_RESOLUTION_M, h - poly[:, 1] / MASK_RESOLUTION_M])
            draw.polygon([tuple(p) for p in px], fill=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    im.save(path, optimize=True)


def export_nuscenes(
    dataset: str | Path,
    out: str | Path,
    *,
    version: str = "v1.0-trainval",
    location: str = "boston-seaport",
    progress: bool = True,
) -> dict:
    """Write ``dataset`` as a nuScenes ``version`` dataroot at ``out``; returns a summary (counts per table)."""
    dataset, out = Path(dataset), Path(out)
    if not re.fullmatch(r"v1\.0-[a-z0-9]+", version):
        raise ValueError(f"--version {version!r}: a nuScenes version looks like v1.0-trainval or v1.0-mini")
    if location not in LOCATIONS:
        raise ValueError(f"--location {location!r}: NuScenesMap loads only {', '.join(LOCATIONS)}")
    try:
        manifest = json.loads((dataset / "manifest.json").read_text())
        splits = json.loads((dataset / "splits.json").read_text())
        world = World.load(dataset / manifest.get("world", "world.json"))
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"{dataset}: not a dataset folder ({exc.filename} missing)") from None
    records = {r["scene"]: r for r in manifest["traversals"]}
    tables: dict[str, list[dict]] = {
        name: []
        for name in (
            "category",
            "attribute",
            "visibility",
            "instance",
            "sample_annotation",
            "sensor",
            "calibrated_sensor",
            "ego_pose",
            "log",
            "scene",
            "sample",
            "sample_data",
            "map",
        )
    }
    sensors: dict[str, str] = {}
    map_token = _token("map", location)
    for rel in tqdm(splits["chronological"], desc="exporting", unit="scene", disable=not progress):
        loaded = load_scene(dataset / rel)
        scene = loaded.scene
        name = scene.scene_id
        log_token = _token("log", name)
        first_us = round(scene.frames[0].timestamp * 1e6)
        tables["log"].append(
            {
                "token": log_token,
                "logfile": name,
                "vehicle": SYNTHETIC_VEHICLE if scene.synthetic else "nmp",
                "date_captured": datetime.fromtimestamp(first_us / 1e6, UTC).strftime("%Y-%m-%d"),
                "location": location,
            }
        )
        calib = {}
        for cam in scene.cameras:
            if cam.name not in sensors:
                sensors[cam.name] = _token("sensor", cam.name)
                tables["sensor"].append({"token": sensors[cam.name], "channel": cam.name, "modality": "camera"})
            m = np.asarray(cam.sensor2ego)
            calib[cam.name] = _token("calibrated_sensor", name, cam.name)
            tables["calibrated_sensor"].append(
                {
                    "token": calib[cam.name],
                    "sensor_token": sensors[cam.name],
                    "translation": m[:3, 3].tolist(),
                    "rotation": matrix_quaternion(m[:3, :3]),
                    "camera_intrinsic": cam.intrinsics,
                }
            )
        samples = [_token("sample", name, k) for k in range(len(scene.frames))]
        for k, frame in enumerate(scene.frames):
            us = round(frame.timestamp * 1e6)
            tables["sample"].append(
                {
                    "token": samples[k],
                    "timestamp": us,
                    "prev": samples[k - 1] if k else "",
                    "next": samples[k + 1] if k + 1 < len(samples) else "",
                    "scene_token": _token("scene", name),
                }
            )
            m = np.asarray(frame.ego2global)
            for cam in scene.cameras:
                sd = _token("sample_data", name, k, cam.name)
                src = loaded.image_path(frame, cam.name)
                filename = f"samples/{cam.name}/{name}__{cam.name}__{us}{src.suffix.lower()}"
                _place(src, out / filename)
                tables["ego_pose"].append(
                    {"token": sd, "timestamp": us, "translation": m[:3, 3].tolist(), "rotation": matrix_quaternion(m)}
                )
                tables["sample_data"].append(
                    {
                        "token": sd,
                        "sample_token": samples[k],
                        "ego_pose_token": sd,
                        "calibrated_sensor_token": calib[cam.name],
                        "timestamp": us,
                        "fileformat": src.suffix.lower().lstrip(".").replace("jpeg", "jpg"),
                        "is_key_frame": True,
                        "height": cam.height,
                        "width": cam.width,
                        "filename": filename,
                        "prev": _token("sample_data", name, k - 1, cam.name) if k else "",
                        "next": _token("sample_data", name, k + 1, cam.name) if k + 1 < len(samples) else "",
                    }
                )
        tables["scene"].append(
            {
                "token": _token("scene", name),
                "log_token": log_token,
                "nbr_samples": len(samples),
                "first_sample_token": samples[0],
                "last_sample_token": samples[-1],
                "name": name,
                "description": weather_description(scene.frames[0].weather),
            }
        )
    expansion = expansion_from_world(world)
    tables["map"].append(
        {
            "token": map_token,
            "log_tokens": [log["token"] for log in tables["log"]],
            "category": "semantic_prior",
            "filename": f"maps/{map_token}.png",
        }
    )
    _mask(world, tuple(expansion["canvas_edge"]), out / "maps" / f"{map_token}.png")
    (out / "maps" / "expansion").mkdir(parents=True, exist_ok=True)
    (out / "maps" / "expansion" / f"{location}.json").write_text(json.dumps(expansion))
    (out / version).mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (out / version / f"{name}.json").write_text(json.dumps(rows, indent=0))
    custom = {f"nmp_{key}": [Path(rel).parent.name for rel in splits[key]] for key in ("train", "test_prior", "test")}
    for rel, rec in sorted(records.items(), key=lambda kv: kv[1]["start_time"]):
        custom.setdefault(f"nmp_area_{rec['area']}", []).append(Path(rel).parent.name)
    (out / version / "splits.json").write_text(json.dumps(custom, indent=1))
    return {
        "dataroot": str(out),
        "version": version,
        "location": location,
        "tables": {name: len(rows) for name, rows in tables.items()},
        "map_layers": {k: len(v) for k, v in expansion.items() if isinstance(v, list) and k != "canvas_edge"},
    }
