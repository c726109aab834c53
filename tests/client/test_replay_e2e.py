"""End to end through a real ``nmp-server`` process on 127.0.0.1: replay, outage (A6), fleet (A7), CLI errors."""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from nmp.client.embedded import EmbeddedServer
from nmp.client.fleet import run_fleet
from nmp.client.inference import FrozenModel
from nmp.client.replay import ReplayOptions, replay_scene
from nmp.client.uploader import UploadPolicy
from nmp.contract import api
from nmp.contract.scene import load_scene
from nmp.model import default_model
from tests.client.conftest import shipped_shape

pytestmark = pytest.mark.e2e

EXAMPLE = Path(__file__).parents[2] / "examples" / "straight-road" / "scene.json"


@pytest.fixture(scope="module")
def small_model() -> FrozenModel:
    """Narrow layers on the shipped model's shape: its prior fusion is what a rebase re-runs per pending
    observation, so it sets the fleet test's time."""
    return FrozenModel(shipped_shape(16, [8, 16, 16]), trained=False, description="test: untrained small model")


def test_cli_replay_twice_reads_the_prior_the_first_run_wrote(tmp_path):
    """A1: the main job — embedded server, persistent store, every output; run 2 starts on run 1's prior."""
    store = tmp_path / "store"
    trained = default_model().meta.trained  # the shipped checkpoint, or fresh weights when none ships
    summaries = []
    for run in ("run-1", "run-2"):
        out = tmp_path / run
        cmd = [sys.executable, "-m", "nmp.client.cli", "replay", str(EXAMPLE), "--store", str(store), "--out", str(out)]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert ("UNTRAINED" in proc.stderr) == (not trained)  # the CLI warns exactly when the weights are fresh
        summary = json.loads((out / "summary.json").read_text())
        assert summary["weights"]["trained"] == trained
        frames = summary["frames"]
        assert frames == 12 and len(list((out / "frames").glob("*.png"))) == frames
        assert len(list((out / "predictions").glob("*.png"))) == frames
        assert summary["all_uploads_committed"] and summary["tiles"]["written"] > 0
        assert set(summary["metrics"]) >= {"iou_divider", "iou_crossing", "iou_boundary", "miou"}
        assert summary["latency_ms"]["p50"] > 0 and summary["bytes"]["down"] > 0 and summary["bytes"]["up"] > 0
        # The vehicle learns what changed by the area's heads request (one per fetch), not per-tile 304s.
        assert summary["cache"]["freshness"] == "heads" and summary["bytes"]["by_kind"]["heads"]["requests"] > 0
        summaries.append(summary)
    first, second = summaries
    assert first["prior"]["frames_with_prior"] < first["frames"]  # frame 0 of run 1 sees the empty prior
    assert second["prior"]["frames_with_prior"] == second["frames"]  # run 2 reads run 1's prior from frame 0


async def test_replay_survives_a_server_outage_and_flushes_on_return(tmp_path, small_model):
    """A6: the server stops after frame 2 and comes back after frame 7: every frame runs, the queue commits."""
    loaded = load_scene(EXAMPLE)
    server = EmbeddedServer(tmp_path / "store", log_path=tmp_path / "server.log")
    server.start()
    try:

        async def outage(k: int) -> None:
            if k == 2:
                server.stop()
            elif k == 7:
                server.start()
            await asyncio.sleep(0.2)  # time for the uploader's flush to meet the outage

        async with httpx.AsyncClient(base_url=server.url, timeout=10.0, headers=server.auth_headers()) as http:
            # Stale after half a second of drive time: each frame's tiles go out at the next frame, so the
            # uploader meets the outage rather than holding its tiles through it.
            uploader = {"policy": UploadPolicy(max_staleness_s=0.5)}
            # 38.4 m tiles: the car reaches tiles during the outage that it has not fetched yet.
            options = ReplayOptions(
                out_dir=tmp_path / "out",
                pictures=False,
                progress=False,
                on_frame=outage,
                uploader=uploader,
                tile_cells=64,
            )
            summary = await replay_scene(loaded, small_model, http, options)
            log = (await http.get(f"/v1/maps/{loaded.scene.map_id}/commits")).json()["commits"]
    finally:
        server.stop()
    assert summary["frames"] == 12
    assert summary["uploads"]["offline_errors"] > 0 and summary["cache"]["offline"] > 0
    assert summary["uploads"]["committed_after_outage"] > 0
    assert summary["all_uploads_committed"] and summary["pending_tiles_at_exit"] == 0
    assert {c["etag"] for c in log} >= set(summary["acked_etags"])


async def test_fleet_of_eight_conflicts_rebases_and_loses_nothing(tmp_path, small_model):
    """A7: eight vehicles on one road at once: conflicts and rebases happen, the log audit finds no lost update."""
    loaded = load_scene(EXAMPLE)
    server = EmbeddedServer(tmp_path / "store", log_path=tmp_path / "server.log")
    with server as url:
        summary = await run_fleet(
            [loaded], 8, small_model, url, out_dir=tmp_path / "fleet", progress=False, token_for=server.token
        )
    assert summary["frames"] == 8 * 12
    assert summary["conflicts"] > 0 and summary["rebases"] > 0
    audit = summary["audit"][loaded.scene.map_id]
    assert audit["acked_writes"] == summary["tiles_written"] > 0
    assert summary["lost_updates"] == 0 and audit["forks"] == 0 and audit["hash_mismatches"] == 0
    assert summary["audit_ok"] and (tmp_path / "fleet" / "fleet_summary.json").is_file()


def _broken_scene(tmp_path: Path, edit) -> Path:
    doc = json.loads(EXAMPLE.read_text())
    for frame in doc["frames"]:
        frame["images"] = {cam: str(EXAMPLE.parent / rel) for cam, rel in frame["images"].items()}
        frame["gt"] = str(EXAMPLE.parent / frame["gt"])
    edit(doc)
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda d: d["frames"][3]["images"].update(CAM_BACK="missing.jpg"), "frames[3].images.CAM_BACK"),
        (lambda d: d["frames"][1]["ego2global"][0].__setitem__(3, math.nan), "frames[1].ego2global"),
        (
            lambda d: d["cameras"][0].__setitem__("sensor2ego", [[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
            "cameras[0].sensor2ego",
        ),
    ],
    ids=["missing-image", "nan-pose", "wrong-matrix-shape"],
)
def test_cli_names_the_file_and_field_of_a_bad_scene(tmp_path, edit, field):
    path = _broken_scene(tmp_path, edit)
    proc = subprocess.run(
        [sys.executable, "-m", "nmp.client.cli", "replay", str(path), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert str(path) in proc.stderr and field in proc.stderr
    assert "Traceback" not in proc.stderr


def test_cli_refuses_a_map_layer_written_by_another_model(tmp_path):
    """A prior means something only to the model that wrote it: same grid, other model → exit 3, layer untouched."""
    scene = load_scene(EXAMPLE).scene
    grid = FrozenModel(default_model().model, trained=True).grid()
    other = api.MapConfig(resolution_m=grid.resolution_m, tile_cells=grid.tile_cells, channels=grid.channels)
    server = EmbeddedServer(tmp_path / "store", log_path=tmp_path / "server.log")
    with server as url:
        created = httpx.put(
            f"{url}{api.map_path(scene.map_id)}",
            json={**other.model_dump(), "model": "nmp-other"},
            headers=server.auth_headers(),
        )
        assert created.status_code == 201
        cmd = [
            sys.executable,
            "-m",
            "nmp.client.cli",
            "replay",
            str(EXAMPLE),
            "--server",
            url,
            "--out",
            str(tmp_path / "o"),
            "--token",
            server.token(),
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        info = httpx.get(f"{url}{api.map_path(scene.map_id)}", headers=server.auth_headers()).json()
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert "another grid or model" in proc.stderr and "Traceback" not in proc.stderr
    assert info["config"]["model"] == "nmp-other" and info["commits"] == 0
