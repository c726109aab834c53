"""A tiny simulated dataset, its nuScenes export, and the official devkit's environment, shared by the tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from nmp.interop.nuscenes import devkit, export_nuscenes
from nmp.sim.dataset import DatasetConfig, write_dataset
from nmp.sim.procedural import generate_city

VERSION = "v1.0-mini"

# A 3 × 3-block city (~310 m square): closed curbs, crossings, both divider kinds; 2 areas × 2 drives × 3 frames.
TINY = DatasetConfig(
    areas=2,
    traversals=2,
    scene_seconds=1.5,
    split_margin_m=5.0,
    test_fraction=0.5,
    moving_vehicles=0,
    parked_vehicles=0,
    height=32,
    width=88,
)


@pytest.fixture(scope="session")
def version() -> str:
    """The table folder the export is written under."""
    return VERSION


@pytest.fixture(scope="session")
def sim_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("interop") / "sim"
    write_dataset(generate_city(0, blocks=(3, 3)), out, TINY, progress=False, workers=1)
    return out


@pytest.fixture(scope="session")
def exported(sim_dataset: Path) -> Path:
    root = sim_dataset.parent / "nuscenes"
    export_nuscenes(sim_dataset, root, version=VERSION, progress=False)
    return root


@pytest.fixture(scope="session")
def devkit_python() -> Path:
    """The official devkit's python (``.venv-nuscenes``, made on first use as ``make test`` does).

    Skipped only when pip cannot reach the package index, and never under ``CI=true``.
    """
    try:
        return devkit.ensure_venv()
    except devkit.DevkitUnavailable as exc:
        if exc.offline and os.environ.get("CI", "").lower() != "true":
            pytest.skip(f"nuscenes-devkit cannot be installed (package index unreachable): {str(exc)[:300]}")
        raise
