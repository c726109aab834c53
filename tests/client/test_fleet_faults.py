"""A fleet against a server that is SIGKILLed again and again: nothing lost, nothing applied twice.

Eight vehicles replay a small scene at once against a real ``python -m nmp.server`` process (tokens
on, one per vehicle); a thread SIGKILLs it at random moments and restarts it on the same store.
Each kill comes after a random uptime, at the next moment a batch write is in flight plus a
random 0–80 ms (so that kills meet writes, some after their commit and before their answer: the
case that used to apply observations twice).  Writes whose answers die with the server are
settled through the commit log (client/uploader.py).  Afterwards the fleet audit must find no
lost update, no lost or duplicated observation, no fork, and every tile read with plain zarr
must equal its head commit.  With the log lookup disabled, 6 of 6 runs here found duplicates.

Sized for CI (2 cores): the tiny untrained model of ``conftest.py`` (10 × 10 BEV cells, C = 8,
64-cell tiles of 64 KiB), frames paced at about 4 Hz, flushes every ~0.3 s so that kills meet writes.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import random
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from nmp.client.fleet import run_fleet
from nmp.client.inference import FrozenModel
from nmp.contract.api import CommitLog, commits_path
from nmp.contract.geometry import TileKey
from nmp.contract.scene import Frame, LoadedScene, Scene, load_scene
from nmp.contract.wire import encode_tile
from nmp.server.storage import read_tile_with_zarr
from tests.support import LiveServer
from tests.support.auth import TEST_PUBLIC_KEY, bearer, token

pytestmark = pytest.mark.e2e

EXAMPLE = Path(__file__).parents[2] / "examples" / "straight-road" / "scene.json"
VEHICLES = 8
KILLS = 12
FRAMES = 40  # per vehicle
FRAME_PAUSE_S = 0.25
SEED = int(os.environ.get("NMP_FAULT_SEED", "9"))  # kill timing; the OS scheduler adds its own


def small_scene(root: Path, frames: int) -> LoadedScene:
    """The example's camera rig with 88 × 32 images, driving east along y = 5 m at 2.4 m/s."""
    example = load_scene(EXAMPLE).scene
    rng = np.random.default_rng(0)
    images = {}
    for cam in example.cameras:
        Image.fromarray(rng.integers(0, 256, (32, 88, 3), dtype=np.uint8)).save(root / f"{cam.name}.png")
        images[cam.name] = f"{cam.name}.png"
    poses = [
        [[1.0, 0.0, 0.0, 2.0 + 1.2 * k], [0.0, 1.0, 0.0, 5.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
        for k in range(frames)
    ]
    scene = Scene(
        scene_id="fault-road",
        map_id="fault-test",
        cameras=example.cameras,
        frames=[Frame(timestamp=0.5 * k, ego2global=m, images=images) for k, m in enumerate(poses)],
        synthetic=True,
    )
    (root / "scene.json").write_text(scene.model_dump_json())
    return load_scene(root / "scene.json")


class WatchWrites(httpx.AsyncBaseTransport):
    """httpx's transport, counting the batch writes in flight (read by the chaos thread)."""

    def __init__(self) -> None:
        self.inner = httpx.AsyncHTTPTransport(limits=httpx.Limits(max_connections=4 * VEHICLES))
        self.in_flight = 0

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        if not request.url.path.endswith("tiles:write"):
            return await self.inner.handle_async_request(request)
        self.in_flight += 1
        try:
            response = await self.inner.handle_async_request(request)
            await response.aread()  # in flight until the whole answer is here
            return response
        finally:
            self.in_flight -= 1

    async def aclose(self) -> None:
        await self.inner.aclose()


class Chaos(threading.Thread):
    """SIGKILL the server ``kills`` times at random moments, restarting it on the same store after each."""

    def __init__(self, server: LiveServer, writes: WatchWrites, kills: int, seed: int) -> None:
        super().__init__(daemon=True)
        self.server, self.writes, self.kills, self.rng = server, writes, kills, random.Random(seed)
        self.done = self.mid_write = 0
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            for _ in range(self.kills):
                time.sleep(self.rng.uniform(0.3, 1.0))  # up at least this long
                deadline = time.monotonic() + 1.0  # then the next write in flight, if one comes soon
                while not self.writes.in_flight and time.monotonic() < deadline:
                    time.sleep(0.001)
                # Somewhere in it: before, during or after its commits (a write takes ~10-40 ms here).
                time.sleep(self.rng.uniform(0.0, 0.08))
                self.mid_write += self.writes.in_flight > 0
                self.server.kill()
                self.done += 1
                time.sleep(self.rng.uniform(0.0, 0.3))  # down a little longer than the restart takes
                self.server.start()
        except BaseException as exc:  # surfaced by the test
            self.error = exc


def all_commits(url: str, map_id: str) -> list:
    out, after = [], 0
    with httpx.Client(base_url=url, timeout=30.0, headers=bearer("fault-test", "read")) as http:
        while after is not None:
            page = CommitLog.model_validate_json(http.get(commits_path(map_id), params={"after": after}).content)
            out.extend(page.commits)
            after = page.next_after
    return out


async def test_fleet_through_repeated_sigkills_loses_nothing_and_applies_nothing_twice(
    tmp_path: Path, tiny_model: FrozenModel
) -> None:
    loaded = small_scene(tmp_path, FRAMES)
    # As in production: tokens required, each vehicle's own (the log's writer is its subject).
    auth = {"NMP_SERVER_AUTH": "true", "NMP_SERVER_AUTH_PUBLIC_KEY": TEST_PUBLIC_KEY.decode()}
    server = LiveServer(tmp_path / "store", env=auth).start()
    writes = WatchWrites()
    chaos = Chaos(server, writes, KILLS, SEED)
    started = time.perf_counter()

    async def pace(frame: int) -> None:
        await asyncio.sleep(FRAME_PAUSE_S)
        if frame == FRAMES - 1:  # every kill lands while the fleet drives, and the audit finds the server up
            await asyncio.to_thread(chaos.join, 120)

    try:
        chaos.start()
        summary = await run_fleet(
            [loaded],
            VEHICLES,
            tiny_model,
            server.url,
            progress=False,
            tile_cells=64,
            on_frame=pace,
            uploader_options={"flush_interval_s": 0.3, "max_backoff_s": 1.0},
            drain_timeout_s=90.0,
            transport=writes,
            token_for=lambda writer: token(writer, "write"),
        )
        elapsed = time.perf_counter() - started
        log = all_commits(server.url, loaded.scene.map_id)
    finally:
        chaos.join(timeout=120)
        server.kill()  # a last SIGKILL; the store is then read without any server
    assert chaos.error is None, f"restart failed: {chaos.error!r}\n{server.log_tail()}"

    audit = summary["audit"][loaded.scene.map_id]
    report = {
        "seed": SEED,
        "kills": chaos.done,
        "kills_with_a_write_in_flight": chaos.mid_write,
        "seconds": round(elapsed, 1),
        "commits": audit["commits"],
        "tiles": audit["tiles"],
        "acked_writes": audit["acked_writes"],
        "acked_observations": audit["acked_observations"],
        "duplicated_observations": audit["duplicated_observations"],
        "lost_observations": audit["lost_observations"],
        "lost_updates": audit["lost_updates"],
        "forks": audit["forks"],
        "unanswered_writes": sum(v["uploads"]["unanswered"] for v in summary["per_vehicle"]),
        "lost_answers_found_in_log": summary["lost_answers_found_in_log"],
        "conflicts": summary["conflicts"],
    }
    print("fault test:", json.dumps(report))
    assert chaos.done >= 10, report
    assert summary["frames"] == VEHICLES * FRAMES and summary["all_uploads_committed"], report
    assert audit["duplicated_observations"] == 0 and audit["lost_observations"] == 0, report
    assert audit["lost_updates"] == 0 and audit["forks"] == 0 and audit["broken_chains"] == 0, report
    assert audit["hash_mismatches"] == 0 and summary["audit_ok"], report
    # Every frame of every vehicle touched at least one tile, and each (frame, tile) is in the log once.
    assert audit["acked_observations"] >= VEHICLES * FRAMES, report

    # Plain zarr, no server: every tile's bytes are its head commit's.
    heads: dict[TileKey, str] = {}
    for c in sorted(log, key=lambda c: c.seq):
        heads[TileKey(c.tx, c.ty)] = c.sha256
    assert len(heads) == audit["tiles"] > 0
    assert {c.writer for c in log} == {f"vehicle-{i:02d}" for i in range(VEHICLES)}
    for key, sha in heads.items():
        tile = read_tile_with_zarr(server.store, loaded.scene.map_id, key)
        assert hashlib.sha256(encode_tile(tile)).hexdigest() == sha, (key, report)
