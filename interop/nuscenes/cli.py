"""``nmp-nuscenes``: nuScenes dataroots in, simulated datasets out (docs/datasets.md).

    nmp-nuscenes import DATAROOT OUT [--version v1.0-mini] [--split nuscenes|geo|NAME]... [--copy-images]
    nmp-nuscenes export DATASET OUT [--version v1.0-trainval] [--location boston-seaport]

Parsing only: the work is in
:mod:`interop.nuscenes.importer` and :mod:`interop.nuscenes.exporter`.  A malformed dataroot ends
with one line naming the file, the record and the field, and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from nmp.contract.scene import SceneError
from nmp.interop.nuscenes.devkit import DevkitUnavailable
from nmp.interop.nuscenes.exporter import LOCATIONS, export_nuscenes
from nmp.interop.nuscenes.importer import import_nuscenes
from nmp.interop.nuscenes.tables import NuScenesFormatError

__all__ = ["main"]


def _import(args: argparse.Namespace) -> int:
    index = import_nuscenes(
        args.dataroot,
        args.version,
        args.out,
        splits=args.split,
        devkit_python=args.devkit_python,
        copy_images=args.copy_images,
        crossing_style=args.crossing,
        progress=not args.no_progress,
    )
    print(f"imported {index['scenes']} scenes, {index['frames']} frames of {', '.join(index['locations'])}")
    for d in index["datasets"]:
        print(f"  {args.out / d['path']}: train {d['train']}, test_prior {d['test_prior']}, test {d['test']} scenes")
    for note in index["notes"]:
        print(f"  note: {note}")
    return 0


def _export(args: argparse.Namespace) -> int:
    summary = export_nuscenes(
        args.dataset, args.out, version=args.version, location=args.location, progress=not args.no_progress
    )
    print(json.dumps(summary["tables"]))
    print(f"wrote {args.out} ({summary['version']}, map {summary['location']})")
    return 0


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="nmp-nuscenes", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    imp = sub.add_parser("import", help="a nuScenes dataroot → dataset folders (nmp-eval --data, nmp-client replay)")
    imp.add_argument("dataroot", type=Path, help="folder with <version>/*.json, samples/, maps/expansion/")
    imp.add_argument("out", type=Path, help="output folder (index.json, maps/, scenes/, <split>/<location>/)")
    imp.add_argument("--version", default="v1.0-mini", help="table folder: v1.0-mini (default), v1.0-trainval, …")
    imp.add_argument(
        "--split",
        action="append",
        help="dataset folders to write (repeatable): nuscenes (the original train/val, needs the devkit's lists), "
        "geo (geography-disjoint: the paper's Boston split), or a custom split of <version>/splits.json; "
        "default: every one available",
    )
    imp.add_argument("--devkit-python", type=Path, help="a python with nuscenes-devkit (default .venv-nuscenes)")
    imp.add_argument("--copy-images", action="store_true", help="copy images into the scenes (default: reference)")
    imp.add_argument(
        "--crossing",
        choices=("fill", "outline"),
        default="fill",
        help="crossings filled (the project's GT, default) or as 5 px outlines (HDMapNet's)",
    )
    imp.add_argument("--no-progress", action="store_true")
    imp.set_defaults(run=_import)
    exp = sub.add_parser("export", help="a dataset folder → a nuScenes dataroot the official devkit loads")
    exp.add_argument("dataset", type=Path, help="dataset folder (nmp-sim dataset layout)")
    exp.add_argument("out", type=Path, help="the dataroot to write")
    exp.add_argument("--version", default="v1.0-trainval", help="table folder name (default v1.0-trainval)")
    exp.add_argument("--location", choices=LOCATIONS, default="boston-seaport", help="the map name NuScenesMap loads")
    exp.add_argument("--no-progress", action="store_true")
    exp.set_defaults(run=_export)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return args.run(args)
    except (NuScenesFormatError, SceneError, DevkitUnavailable, FileNotFoundError, ValueError) as exc:
        print(f"nmp-nuscenes {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
