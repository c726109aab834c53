"""A nuScenes dataroot → the project's dataset folders (the ``nmp-sim dataset`` layout), one per split and city.

Layout of the output (docs/datasets.md)::

    OUT/
      index.json                    what was imported: dataroot, version, cities, the dataset folders
      maps/<location>.json          each city's map expansion as a project vector map (world.json format)
      scenes/<scene>/scene.json     one per nuScenes scene (contract.scene): six cameras, keyframes, GT
      scenes/<scene>/gt/KKKK.png    GT rasterised from the map expansion at the keyframe's ego pose
      <split>/<location>/           a dataset folder: manifest.json + splits.json naming ../../scenes/…

A dataset folder holds one city because a city is one map layer (its own metric frame): the
prior of one must never be read in another.  Images stay in the dataroot (``scene.json`` names
them by relative path) unless ``copy_images``.

What a frame is: a nuScenes *sample* (keyframe, 2 Hz); its cameras are the sample's keyframe
``sample_data`` of every ``CAM_*`` channel; its ``ego2global`` is the ego pose of the sample's
``LIDAR_TOP`` keyframe when there is one (as HDMapNet uses), else that of ``CAM_FRONT`` (or the first
camera).  Weather comes from the scene description ("rain", "night"), as in the paper's Table 5.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from nmp.contract.geometry import Pose
from nmp.contract.scene import Camera, Frame, Scene, save_gt
from nmp.interop.nuscenes import devkit
from nmp.interop.nuscenes.mapexp import world_from_expansion
from nmp.interop.nuscenes.splits import SceneSplit, SceneTrack, custom_splits, geography_split, official_split
from nmp.interop.nuscenes.tables import (
    CalibratedSensorRecord,
    NuScenesFormatError,
    SampleDataRecord,
    SampleRecord,
    SceneRecord,
    Tables,
    transform,
)
from nmp.maps.gt import GT_BEV, GtRasterizer
from nmp.sim.cameras import CAMERA_NAMES

__all__ = ["INDEX_VERSION", "NUSCENES_ATTRIBUTION", "SYNTHETIC_VEHICLE", "import_nuscenes", "weather_of"]

INDEX_VERSION = 1
SYNTHETIC_VEHICLE = "nmp-sim"
"""``log.vehicle`` of scenes the exporter wrote from a simulated dataset (imported as ``synthetic``)."""
NUSCENES_ATTRIBUTION = (
    "nuScenes by Motional, CC BY-NC-SA 4.0 (https://www.nuscenes.org/terms-of-use); non-commercial use only"
)


def weather_of(description: str) -> str:
    """The scene format's weather from a nuScenes scene description (its words "rain" and "night")."""
    d = description.lower()
    rain, night = "rain" in d, "night" in d
    return "night-rain" if rain and night else "rain" if rain else "night" if night else "clear"


@dataclass
class _Keyframe:
    sample: SampleRecord
    cams: dict[str, SampleDataRecord]
    pose_sd: SampleDataRecord


def _walk(tables: Tables, scene: SceneRecord) -> list[SampleRecord]:
    """The scene's samples from ``first_sample_token`` along ``next``, checked against the scene record."""
    ref = ("scene", scene, "first_sample_token")
    out, token = [], scene.first_sample_token
    while token and len(out) <= scene.nbr_samples:
        sample = tables.get("sample", token, referrer=ref)
        if sample.scene_token != scene.token:
            raise NuScenesFormatError(
                f"{tables.version}/sample.json: record (token {sample.token!r}) field scene_token: "
                f"{sample.scene_token!r}, but it is on the chain of scene {scene.name!r} ({scene.token!r})"
            )
        out.append(sample)
        token, ref = sample.next, ("sample", sample, "next")
    if len(out) != scene.nbr_samples or out[-1].token != scene.last_sample_token:
        raise NuScenesFormatError(
            f"{tables.version}/scene.json: record (token {scene.token!r}) field nbr_samples: "
            f"{scene.nbr_samples}, but the sample chain from first_sample_token has {len(out)} samples"
            + ("" if out[-1].token == scene.last_sample_token else " and does not end at last_sample_token")
        )
    return out


def _keyframes(tables: Tables) -> dict[str, dict[str, SampleDataRecord]]:
    """sample token → channel → its keyframe ``sample_data``."""
    out: dict[str, dict[str, SampleDataRecord]] = {}
    for sd in tables.table("sample_data"):
        if sd.is_key_frame:
            cs = tables.records["calibrated_sensor"][sd.calibrated_sensor_token]
            channel = tables.records["sensor"][cs.sensor_token].channel
            out.setdefault(sd.sample_token, {})[channel] = sd
    return out


def _camera(tables: Tables, sd: SampleDataRecord, dataroot: Path) -> Camera:
    cs: CalibratedSensorRecord = tables.records["calibrated_sensor"][sd.calibrated_sensor_token]
    channel = tables.records["sensor"][cs.sensor_token].channel
    k = np.asarray(cs.camera_intrinsic, dtype=np.float64)
    if k.shape != (3, 3) or not np.isfinite(k).all():
        raise NuScenesFormatError(
            f"{tables.version}/calibrated_sensor.json: record (token {cs.token!r}) field camera_intrinsic: "
            f"a camera ({channel}) needs a finite 3x3 matrix, got {cs.camera_intrinsic!r}"
        )
    width, height = sd.width, sd.height
    if not (width and height):  # some nuScenes-style sets leave them 0: read the image header
        with Image.open(dataroot / sd.filename) as im:
            width, height = im.size
    return Camera(
        name=channel,
        width=width,
        height=height,
        intrinsics=k.tolist(),
        sensor2ego=transform(cs.translation, cs.rotation).tolist(),
    )


def _folder_name(name: str, token: str) -> str:
    clean = re.sub(r"[^A-Za-z0-9._-]", "_", name)
    return clean if clean.strip("._") else token


class _SceneWriter:
    """Writes one nuScenes scene as a ``scene.json`` folder (cameras, keyframes, GT)."""

    def __init__(self, tables: Tables, out: Path, *, copy_images: bool, gt: dict[str, GtRasterizer]) -> None:
        self.tables, self.out, self.copy_images, self.gt = tables, out, copy_images, gt
        self.dataroot = tables.dataroot
        self.keyframes = _keyframes(tables)

    def frames_of(self, scene: SceneRecord) -> list[_Keyframe]:
        v = self.tables.version
        out = []
        for sample in _walk(self.tables, scene):
            channels = self.keyframes.get(sample.token, {})
            cams = {c: sd for c, sd in channels.items() if c.startswith("CAM_")}
            if not cams:
                raise NuScenesFormatError(f"{v}/sample_data.json: sample {sample.token!r} has no camera keyframe")
            pose_sd = channels.get("LIDAR_TOP") or cams.get("CAM_FRONT") or cams[sorted(cams)[0]]
            out.append(_Keyframe(sample, cams, pose_sd))
        names = set(out[0].cams)
        for kf in out:
            if set(kf.cams) != names:
                raise NuScenesFormatError(
                    f"{v}/sample_data.json: sample {kf.sample.token!r} of scene {scene.name!r} has camera keyframes "
                    f"{sorted(kf.cams)}, the scene's first sample {sorted(names)}"
                )
        return out

    def write(self, scene: SceneRecord, location: str, folder: str, synthetic: bool) -> tuple[Scene, SceneTrack]:
        v = self.tables.version
        keyframes = self.frames_of(scene)
        order = [c for c in CAMERA_NAMES if c in keyframes[0].cams] + sorted(set(keyframes[0].cams) - set(CAMERA_NAMES))
        cameras = [_camera(self.tables, keyframes[0].cams[c], self.dataroot) for c in order]
        out = self.out / "scenes" / folder
        (out / "gt").mkdir(parents=True, exist_ok=True)
        if self.copy_images:
            (out / "images").mkdir(exist_ok=True)
        weather = weather_of(scene.description)
        frames, poses = [], []
        for k, kf in enumerate(keyframes):
            for cam in cameras:  # one calibration per scene in the scene format
                sd = kf.cams[cam.name]
                if _camera(self.tables, sd, self.dataroot).model_dump() != cam.model_dump():
                    raise NuScenesFormatError(
                        f"{v}/sample_data.json: record (token {sd.token!r}) field calibrated_sensor_token: "
                        f"{cam.name} calibration changes within scene {scene.name!r}"
                    )
            ego = self.tables.records["ego_pose"][kf.pose_sd.ego_pose_token]
            ego2global = transform(ego.translation, ego.rotation)
            pose = Pose.from_matrix(ego2global)
            images = {c.name: self._image(kf.cams[c.name], out, k) for c in cameras}
            gt_rel = f"gt/{k:04d}.png"
            save_gt(out / gt_rel, self.gt[location](pose, GT_BEV))
            frames.append(
                Frame(
                    timestamp=kf.sample.timestamp / 1e6,
                    ego2global=ego2global.tolist(),
                    weather=weather,
                    images=images,
                    gt=gt_rel,
                )
            )
            poses.append(pose)
        if any(b.timestamp <= a.timestamp for a, b in zip(frames, frames[1:])):
            raise NuScenesFormatError(f"{v}/sample.json: samples of scene {scene.name!r} are not in increasing time")
        doc = Scene(
            scene_id=folder,
            map_id=location,
            cameras=cameras,
            frames=frames,
            gt_resolution_m=GT_BEV.resolution_m,
            bev_x_range=GT_BEV.x_range,
            bev_y_range=GT_BEV.y_range,
            synthetic=synthetic,
        )
        (out / "scene.json").write_text(doc.model_dump_json(indent=1))
        return doc, SceneTrack(folder, location, frames[0].timestamp, tuple(poses))

    def _image(self, sd: SampleDataRecord, out: Path, k: int) -> str:
        src = self.dataroot / sd.filename
        if not src.is_file():
            raise NuScenesFormatError(
                f"{self.tables.version}/sample_data.json: record (token {sd.token!r}) field filename: "
                f"image file not found: {src}"
            )
        if not self.copy_images:
            return Path(os.path.relpath(src.resolve(), out.resolve())).as_posix()
        cs = self.tables.records["calibrated_sensor"][sd.calibrated_sensor_token]
        rel = f"images/{k:04d}_{self.tables.records['sensor'][cs.sensor_token].channel}{src.suffix}"
        shutil.copyfile(src, out / rel)
        return rel


def _split_lists(
    wanted: Sequence[str] | None,
    tables: Tables,
    tracks: list[SceneTrack],
    devkit_python: Path | None,
    notes: list[str],
) -> list[SceneSplit]:
    names = {t.name for t in tracks}
    custom = custom_splits(tables.dataroot, tables.version, tracks, GT_BEV)
    available = ["nuscenes", "geo", *sorted({s.name for s in custom})]
    chosen = available if wanted is None else list(wanted)
    if unknown := [s for s in chosen if s not in available]:
        raise ValueError(f"unknown split {unknown[0]!r}: this dataroot offers {', '.join(available)}")
    out: list[SceneSplit] = []
    for split in chosen:
        if split == "nuscenes":
            python = devkit.find_devkit_python(devkit_python)
            if python is None:
                msg = (
                    "the original split needs nuscenes-devkit's scene lists: make the devkit environment "
                    "(make .venv-nuscenes/.stamp) or pass --devkit-python"
                )
                if wanted is not None:
                    raise ValueError(msg)
                notes.append(f"split nuscenes skipped: {msg}")
                continue
            lists = devkit.official_splits(python)
            found = official_split(tracks, lists, tables.version, GT_BEV)
            if not found and wanted is None:
                notes.append("split nuscenes skipped: no scene of this dataroot is in the devkit's lists")
            out += found
        elif split == "geo":
            found = geography_split(tracks, GT_BEV)
            skipped = sorted({t.location for t in tracks} - {s.location for s in found})
            if skipped:
                notes.append(f"split geo: no line leaves train and scored test scenes in {', '.join(skipped)}")
            out += found
        else:
            out += [s for s in custom if s.name == split]
    for s in out:
        assert set(s.scenes) <= names
    return out


def _write_split(out: Path, split: SceneSplit, docs: dict[str, Scene], attribution: str, source: dict) -> dict:
    folder = out / split.name / split.location
    folder.mkdir(parents=True, exist_ok=True)
    rel = {s: f"../../scenes/{s}/scene.json" for s in split.scenes}
    start = {s: docs[s].frames[0].timestamp for s in split.scenes}
    chrono = sorted(split.scenes, key=lambda s: (start[s], s))
    records = []
    for s in chrono:
        area, traversal = split.areas[s]
        scene = docs[s]
        xy = np.array([[f.ego2global[0][3], f.ego2global[1][3]] for f in scene.frames])
        records.append(
            {
                "scene": rel[s],
                "area": area,
                "split": split.role(s),
                "traversal": traversal,
                "start_time": start[s],
                "weather": scene.frames[0].weather,
                "frames": len(scene.frames),
                "distance_m": round(float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()), 2),
            }
        )
    splits = {
        "source": {**source, "split": split.name},
        "train": [rel[s] for s in chrono if s in split.train],
        "test_prior": [rel[s] for s in chrono if s in split.test_prior],
        "test": [rel[s] for s in chrono if s in split.test],
        "chronological": [rel[s] for s in chrono],
    }
    weather = Counter()
    for r in records:
        weather[r["weather"]] += r["frames"]
    manifest = {
        "version": 1,
        "map_id": split.location,
        "world": f"../../maps/{split.location}.json",
        "attribution": attribution,
        "source": {**source, "split": split.name},
        "scenes": len(records),
        "frames": sum(r["frames"] for r in records),
        "km_driven": round(sum(r["distance_m"] for r in records) / 1000, 3),
        "time_span": [records[0]["start_time"], records[-1]["start_time"]],
        "splits": {
            role: {
                "areas": len({r["area"] for r in records if r["split"] == role}),
                "frames": sum(r["frames"] for r in records if r["split"] == role),
            }
            for role in ("train", "test")
        },
        "weather_frames": dict(weather),
        "areas": {
            a: {
                "split": next(r["split"] for r in records if r["area"] == a),
                "traversals": sum(r["area"] == a for r in records),
                "frames": sum(r["frames"] for r in records if r["area"] == a),
            }
            for a in sorted({r["area"] for r in records})
        },
        "traversals": records,
    }
    (folder / "splits.json").write_text(json.dumps(splits, indent=1))
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return {
        "path": f"{split.name}/{split.location}",
        "split": split.name,
        "location": split.location,
        "train": len(split.train),
        "test_prior": len(split.test_prior),
        "test": len(split.test),
    }


def import_nuscenes(
    dataroot: str | Path,
    version: str,
    out: str | Path,
    *,
    splits: Sequence[str] | None = None,
    devkit_python: str | Path | None = None,
    copy_images: bool = False,
    crossing_style: str = "fill",
    progress: bool = True,
) -> dict:
    """Import ``dataroot``/``version`` into ``out``; returns the index (also ``out/index.json``).

    ``splits``: which dataset folders to write (``nuscenes``, ``geo``, or a custom split of the
    dataroot's ``<version>/splits.json``); default every one available.  Raises
    :class:`NuScenesFormatError` for a malformed dataroot, ``ValueError`` for bad options.
    """
    dataroot, out = Path(dataroot), Path(out)
    tables = Tables.load(dataroot, version)
    scenes = sorted(tables.table("scene"), key=lambda s: s.name)
    if not scenes:
        raise NuScenesFormatError(f"{version}/scene.json: no scenes")
    logs = {s.token: tables.get("log", s.log_token, referrer=("scene", s, "log_token")) for s in scenes}
    locations = sorted({log.location for log in logs.values()})
    for loc in locations:
        if not re.fullmatch(r"[a-z0-9][a-z0-9._-]{0,63}", loc):
            raise NuScenesFormatError(f"{version}/log.json: field location: {loc!r} is not a valid map id")
    out.mkdir(parents=True, exist_ok=True)
    (out / "maps").mkdir(exist_ok=True)
    synthetic = all(log.vehicle == SYNTHETIC_VEHICLE for log in logs.values())
    attributions = {}
    rasterisers = {}
    for loc in locations:
        world = world_from_expansion(dataroot / "maps" / "expansion" / f"{loc}.json", loc)
        attributions[loc] = world.attribution or ("" if synthetic else NUSCENES_ATTRIBUTION)
        world.attribution = attributions[loc]
        world.save(out / "maps" / f"{loc}.json")
        rasterisers[loc] = GtRasterizer(world, crossing_style=crossing_style)
    writer = _SceneWriter(tables, out, copy_images=copy_images, gt=rasterisers)
    folders = {s.token: _folder_name(s.name, s.token) for s in scenes}
    if len(set(folders.values())) != len(folders):
        dup = Counter(folders.values()).most_common(1)[0][0]
        raise NuScenesFormatError(f"{version}/scene.json: field name: two scenes are named {dup!r}")
    docs: dict[str, Scene] = {}
    tracks: list[SceneTrack] = []
    for scene in tqdm(scenes, desc="importing", unit="scene", disable=not progress):
        loc = logs[scene.token].location
        doc, track = writer.write(scene, loc, folders[scene.token], logs[scene.token].vehicle == SYNTHETIC_VEHICLE)
        docs[doc.scene_id] = doc
        tracks.append(track)
    # Custom split files name nuScenes scenes; the folders carry the (sanitised) names.
    notes: list[str] = []
    source = {"dataroot": str(dataroot), "nuscenes_version": version}
    chosen = _split_lists(splits, tables, tracks, Path(devkit_python) if devkit_python else None, notes)
    datasets = [_write_split(out, s, docs, attributions[s.location], source) for s in chosen]
    index = {
        "version": INDEX_VERSION,
        **source,
        "locations": locations,
        "scenes": len(docs),
        "frames": sum(len(d.frames) for d in docs.values()),
        "synthetic": synthetic,
        "crossing_style": crossing_style,
        "images": "copied" if copy_images else "referenced in the dataroot",
        "datasets": datasets,
        "notes": notes,
    }
    (out / "index.json").write_text(json.dumps(index, indent=1))
    return index
