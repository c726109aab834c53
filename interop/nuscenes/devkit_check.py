"""Read a dataroot with the official nuScenes devkit and print what it sees as one JSON line.

Runs in the devkit's own environment (``.venv-nuscenes``, see ``devkit.py``), so it imports nothing
from this project:

    .venv-nuscenes/bin/python interop/nuscenes/devkit_check.py DATAROOT VERSION

Everything comes through the devkit's API: ``NuScenes`` (scenes, the sample chains, each keyframe's
``sample_data``, ego pose, calibrated sensor, image path), ``get_scenes_of_split`` (custom splits)
and ``NuScenesMap`` (layer sizes, the geometry of lines and polygons, ``get_map_geom`` around the
first pose).
"""

from __future__ import annotations

import json
import os
import sys


def main(dataroot: str, version: str) -> dict:
    from nuscenes import NuScenes
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.utils.splits import get_scenes_of_split

    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    scenes = {}
    locations = set()
    for scene in nusc.scene:
        log = nusc.get("log", scene["log_token"])
        locations.add(log["location"])
        frames = []
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            cams = {}
            for channel, sd_token in sample["data"].items():
                sd = nusc.get("sample_data", sd_token)
                pose = nusc.get("ego_pose", sd["ego_pose_token"])
                cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                path, _, intrinsic = nusc.get_sample_data(sd_token)
                cams[channel] = {
                    "file_exists": os.path.isfile(path),
                    "width": sd["width"],
                    "height": sd["height"],
                    "ego_translation": pose["translation"],
                    "ego_rotation": pose["rotation"],
                    "sensor_translation": cs["translation"],
                    "sensor_rotation": cs["rotation"],
                    "intrinsic": intrinsic.tolist() if intrinsic is not None else None,
                }
            frames.append({"timestamp": sample["timestamp"], "cameras": cams})
            token = sample["next"]
        scenes[scene["name"]] = {
            "nbr_samples": scene["nbr_samples"],
            "location": log["location"],
            "description": scene["description"],
            "frames": frames,
        }
    splits = {}
    custom = os.path.join(dataroot, version, "splits.json")
    if os.path.isfile(custom):
        with open(custom) as f:
            for name in json.load(f):
                splits[name] = get_scenes_of_split(name, nusc)
    maps = {}
    for location in sorted(locations):
        m = NuScenesMap(dataroot=dataroot, map_name=location)
        first = next(s for s in scenes.values() if s["location"] == location)["frames"][0]["cameras"]
        x, y = next(iter(first.values()))["ego_translation"][:2]
        patch = m.get_map_geom(
            (x, y, 60.0, 30.0), 0.0, ["lane_divider", "road_divider", "ped_crossing", "road_segment"]
        )
        maps[location] = {
            "layers": {name: len(getattr(m, name)) for name in m.non_geometric_layers},
            "divider_length_m": sum(m.extract_line(r["line_token"]).length for r in m.lane_divider + m.road_divider),
            "crossing_area_m2": sum(m.extract_polygon(r["polygon_token"]).area for r in m.ped_crossing),
            "road_segment_area_m2": sum(m.extract_polygon(r["polygon_token"]).area for r in m.road_segment),
            "patch_geoms": {name: len(geoms) for name, geoms in patch},
            "mask_shape": list(nusc.get("map", nusc.map[0]["token"])["mask"].mask().shape),
        }
    return {"version": version, "samples": len(nusc.sample), "scenes": scenes, "splits": splits, "maps": maps}


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], sys.argv[2])))
