"""The upload spool: updates outlive an unreachable server and a killed client, exactly once; bad paths; admin keys.

Each drive is the real CLI (``python -m nmp.client.cli replay``) against a real server process, and
the proof is the commit log: every (observation, tile) the spool held must be in exactly one commit
of that tile (``client.audit.observation_faults``), and no observation of the run in two.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from nmp.client.audit import observation_faults
from nmp.client.embedded import EmbeddedServer, free_port
from nmp.client.spool import read_spool
from nmp.client.tiles import TileClient
from nmp.contract.geometry import GridSpec
from nmp.contract.observations import ObservationIds
from nmp.contract.scene import load_scene
from tests.support import LiveServer

EXAMPLE = Path(__file__).parents[2] / "examples" / "straight-road" / "scene.json"
EXIT_SPOOLED = 4


def replay_cmd(url: str, token: str, tmp_path: Path, out: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "nmp.client.cli",
        "replay",
        str(EXAMPLE),
        "--server",
        url,
        "--token",
        token,
        "--no-pictures",
        "--cache-dir",
        str(tmp_path / "cache"),
        "--out",
        str(tmp_path / out),
    ]


def spool_folder(tmp_path: Path) -> Path:
    found = list((tmp_path / "cache").glob("spool/*"))
    assert len(found) == 1, found
    return found[0]


def commit_log(server: EmbeddedServer) -> list:
    map_id = load_scene(EXAMPLE).scene.map_id

    async def go():
        async with httpx.AsyncClient(base_url=server.url, timeout=30.0) as http:
            # The grid does not matter for reading the log.
            return await TileClient(http, map_id, GridSpec(1.0, 8, 1), token=server.token("auditor", "read")).commits()

    return asyncio.run(go())


def assert_exactly_once(commits: list, run: str, spooled: dict) -> None:
    """Every spooled (observation, tile) is in one commit of that tile; no observation of ``run`` is in two."""
    per_tile: dict = {}
    for seq, keys in spooled.items():
        for key in keys:
            per_tile.setdefault(key, []).append(seq)
    acked = {key: ObservationIds.of(run, seqs) for key, seqs in per_tile.items()}
    n, lost, duplicated = observation_faults(commits, [acked])
    assert n == sum(len(k) for k in spooled.values()) > 0
    assert (lost, duplicated) == (0, 0)


def run_ok(cmd: list[str]) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.mark.e2e
def test_a_drive_with_the_server_down_is_spooled_and_sent_by_the_next_run(tmp_path: Path) -> None:
    server = EmbeddedServer(tmp_path / "store", port=free_port(), log_path=tmp_path / "server.log")  # not started
    cmd = replay_cmd(server.url, server.token(), tmp_path, "run-1")
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert first.returncode == EXIT_SPOOLED, first.stderr[-3000:]
    reason = first.stderr.strip().splitlines()[-1]
    folder = spool_folder(tmp_path)
    assert reason.startswith("error: 12 observations") and str(folder) in reason and "Traceback" not in first.stderr
    run, spooled = read_spool(folder)
    assert len(spooled) == 12  # every frame of the drive

    with server:
        run_ok(replay_cmd(server.url, server.token(), tmp_path, "run-2"))
        commits = commit_log(server)
    assert read_spool(folder)[1] == {}  # all sent
    assert_exactly_once(commits, run, spooled)
    # The second drive continued the run: its own frames are new seqs, none committed twice either.
    assert observation_faults(commits)[2] == 0
    named = {s for c in commits if c.observations for lo, hi in ObservationIds.parse(c.observations).ranges
             for s in range(lo, hi + 1)}  # fmt: skip
    assert named == set(range(1, 25))


@pytest.mark.e2e
def test_a_client_killed_mid_drive_sends_its_spool_on_the_next_run_exactly_once(tmp_path: Path) -> None:
    server = EmbeddedServer(tmp_path / "store", log_path=tmp_path / "server.log")
    with server:
        cmd = replay_cmd(server.url, server.token(), tmp_path, "run-1")
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 240
            while not list((tmp_path / "cache").glob("spool/*/obs-000000000006.nmpo")):
                assert proc.poll() is None and time.monotonic() < deadline, "the drive ended before the kill"
                time.sleep(0.01)
            os.kill(proc.pid, signal.SIGKILL)
        finally:
            proc.wait()
        assert proc.returncode == -signal.SIGKILL
        run, spooled = read_spool(spool_folder(tmp_path))
        assert spooled  # mid-drive: tiles were held (the car still in them), so updates were pending

        run_ok(replay_cmd(server.url, server.token(), tmp_path, "run-2"))
        commits = commit_log(server)
    assert read_spool(spool_folder(tmp_path))[1] == {}
    assert_exactly_once(commits, run, spooled)
    assert observation_faults(commits)[2] == 0  # nothing of either process committed twice


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--store", "{file}"], "--store {file}: not a folder"),
        (["--store", "/proc/x/store"], "--store /proc/x/store: cannot create it"),
        (["--cache-dir", "{file}"], "--cache-dir {file}: not a folder"),
        (["--out", "{file}"], "--out {file}: not a folder"),
        (["--scene", "{tmp}/missing.json"], "cannot read scene file"),
    ],
    ids=["store-file", "store-proc", "cache-file", "out-file", "scene-missing"],
)
def test_a_bad_path_is_one_line_and_exit_2(tmp_path: Path, args: list[str], message: str) -> None:
    file = tmp_path / "a-file"
    file.write_text("not a folder")
    fill = {"file": str(file), "tmp": str(tmp_path)}
    args = [a.format(**fill) for a in args]
    scene = str(EXAMPLE)
    if args[0] == "--scene":
        scene, args = args[1], []
    cmd = [sys.executable, "-m", "nmp.client.cli", "replay", scene, "--out", str(tmp_path / "out"), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]  # one line
    assert message.format(**fill) in proc.stderr and "Traceback" not in proc.stderr
    assert "listening" not in proc.stderr and not (tmp_path / ".nmp").exists()  # nothing started


def key_files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.suffix == ".pem" or "key" in p.name}


@pytest.mark.e2e
def test_admin_quarantine_never_creates_key_material_and_works_as_documented(tmp_path: Path) -> None:
    """``nmp-server quarantine --subject vehicle-07 --server URL``: it signs with the store's existing key."""
    server = LiveServer(tmp_path / ".nmp" / "store").start()  # the default store, seen from tmp_path
    try:
        before = key_files(tmp_path)
        assert before  # the server's first start made its key pair
        elsewhere = tmp_path / "elsewhere"
        elsewhere.mkdir()
        quarantine = [sys.executable, "-m", "nmp.server", "quarantine", "--subject", "vehicle-07", "--server"]

        # Run where no store is: one clear line, exit 2, and no key made anywhere.
        proc = subprocess.run([*quarantine, server.url], capture_output=True, text=True, timeout=120, cwd=elsewhere)
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
        assert "no signing key" in proc.stderr and "--store" in proc.stderr and "--token" in proc.stderr
        assert key_files(tmp_path) == before and not (elsewhere / ".nmp").exists()

        # As documented, next to the server's store: it authenticates with that store's key.
        proc = subprocess.run([*quarantine, server.url], capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        assert '"subject": "vehicle-07"' in proc.stdout and "revoked every token of 'vehicle-07'" in proc.stderr
        # ... or from anywhere with --store
        proc = subprocess.run(
            [*quarantine, server.url, "--store", str(server.store), "--no-revoke"],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=elsewhere,
        )
        assert proc.returncode == 0, proc.stderr
        assert key_files(tmp_path) == before
    finally:
        server.stop()
