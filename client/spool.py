"""The upload spool: this vehicle's pending observations on disk, so that they outlive the process.

An observation (one frame: its pose, its BEV features ``o``, the tiles it wrote) is written to the
spool *before* the frame loop hands it to the uploader, and its file is removed once every tile it
touched has committed it (or the server refused it for good).  A process that exits with updates
pending — the server unreachable, killed, the power cut — leaves them here; the next start on the
same cache folder takes them back (:meth:`UploadSpool.recover`), re-fuses each one into the tiles
it still owes, and uploads them under the same run id, so the server's observation ids and the
uploader's log lookup (``Uploader._settle_unanswered``) keep every observation exactly once.

Layout, in the cache folder, one folder per map layer named like its tile folder
(``client.cache.cache_folder``: map id + a digest of grid and model, so another model never reads
them)::

    spool/<map>-<digest>/run.json        {"run": "<run id>", "last_seq": N}: the run the files
                                         belong to, and the highest seq it may have issued (a
                                         restart continues after it)
    spool/<map>-<digest>/obs-<seq>.nmpo  NMPO, u32 header length, JSON header (run, seq, pose,
                                         time, tiles, shape, sha256), the float16 features
    spool/<map>-<digest>/.lock           flock: one process per spool

Every file is written to a temp file, fsynced, ``os.replace``d, and the folder fsynced: after a
crash or a power cut a file is whole or absent.  A removal is followed by an fsync of the folder.

Bounded by ``max_entries`` files and ``max_bytes``: when full, :meth:`UploadSpool.add` refuses
(returns False) and the frame's observation is not recorded — the frame loop still produces its
local map, but does not fuse it into the tiles nor upload it (``spool.refused``, logged): the car
never acknowledges an update it could not keep.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import re
import secrets
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nmp.client.cache import fsync_dir, write_atomic
from nmp.contract.geometry import Pose, TileKey

log = logging.getLogger(__name__)

SPOOL_DIRNAME = "spool"
RUN_FILE = "run.json"
OBS_MAGIC = b"NMPO"
_OBS_FILE = re.compile(r"^obs-([0-9]{1,19})\.nmpo$")
_MAX_HEADER = 64 * 1024
DEFAULT_MAX_ENTRIES = 8192
DEFAULT_MAX_BYTES = 2 << 30  # 2 GiB: about 6,500 frames of the shipped model (320 KB of features each)


class SpoolError(OSError):
    """The spool folder cannot be used (not a folder, not writable, held by another process)."""


@dataclass
class SpooledObservation:
    """One observation as the spool keeps it."""

    run: str
    seq: int
    pose: Pose
    time_s: float
    keys: frozenset[TileKey]  # the tiles it still owes a commit to (when spooled: all it wrote)
    features: np.ndarray  # C × H × W float16


@dataclass
class SpoolStats:
    spooled: int = 0  # observations written to the spool this run
    recovered: int = 0  # observations taken back from an earlier run at the start
    recovered_tiles: int = 0  # (observation, tile) pairs they still owed
    refused: int = 0  # observations not recorded because the spool was full
    rejected_files: int = 0  # unreadable spool files found at the start (kept aside, never sent)


def encode_observation(obs: SpooledObservation) -> bytes:
    payload = np.ascontiguousarray(obs.features, dtype="<f2").tobytes()
    header = {
        "run": obs.run,
        "seq": obs.seq,
        "pose": [obs.pose.x, obs.pose.y, obs.pose.yaw],
        "time_s": obs.time_s,
        "tiles": sorted([k.tx, k.ty] for k in obs.keys),
        "shape": list(obs.features.shape),
        "sha256": hashlib.sha256(payload).hexdigest(),
    }
    raw = json.dumps(header).encode()
    return b"".join([OBS_MAGIC, struct.pack("<I", len(raw)), raw, payload])


def decode_observation(data: bytes) -> SpooledObservation:
    """An observation file's content; :class:`ValueError` unless it is intact."""
    if len(data) < 8 or data[:4] != OBS_MAGIC:
        raise ValueError("not a spool file (bad magic)")
    (n,) = struct.unpack_from("<I", data, 4)
    if n > _MAX_HEADER or 8 + n > len(data):
        raise ValueError(f"header length {n} does not fit the file ({len(data)} bytes)")
    h = json.loads(data[8 : 8 + n])
    payload = data[8 + n :]
    if not isinstance(h, dict) or hashlib.sha256(payload).hexdigest() != h.get("sha256"):
        raise ValueError("payload does not match its digest")
    shape = tuple(int(s) for s in h["shape"])
    features = np.frombuffer(payload, dtype="<f2").reshape(shape).copy()
    x, y, yaw = (float(v) for v in h["pose"])
    keys = frozenset(TileKey(int(tx), int(ty)) for tx, ty in h["tiles"])
    return SpooledObservation(str(h["run"]), int(h["seq"]), Pose(x, y, yaw), float(h["time_s"]), keys, features)


@dataclass
class _Entry:
    path: Path
    size: int
    outstanding: set[TileKey] = field(default_factory=set)


class UploadSpool:
    """The spool of one vehicle in ``folder`` (created); :class:`SpoolError` if it cannot be used."""

    def __init__(
        self, folder: Path, *, max_entries: int = DEFAULT_MAX_ENTRIES, max_bytes: int = DEFAULT_MAX_BYTES
    ) -> None:
        self.folder = Path(folder)
        self.max_entries = max_entries
        self.max_bytes = max_bytes
        self.stats = SpoolStats()
        self.run: str | None = None
        self.last_seq = 0  # the highest seq the run may have issued, as run.json says
        self._entries: dict[int, _Entry] = {}
        self._lock_fd: int | None = None
        self._full_warned = False
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            self._lock_fd = os.open(self.folder / ".lock", os.O_RDWR | os.O_CREAT, 0o600)
        except OSError as exc:
            raise SpoolError(f"cannot use the upload spool {self.folder}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self._lock_fd)
            self._lock_fd = None
            raise SpoolError(f"the upload spool {self.folder} is in use by another process") from None

    # -- at the start ----------------------------------------------------------------------------
    def recover(self) -> list[SpooledObservation]:
        """The observations an earlier process left, in seq order; sets :attr:`run` and :attr:`last_seq`.

        With none left, a fresh run id is chosen.  A file that is not intact (a disk error) is
        renamed ``*.bad`` and counted, never sent.
        """
        run_doc: dict = {}
        try:
            run_doc = json.loads((self.folder / RUN_FILE).read_text())
        except FileNotFoundError:
            pass
        except (OSError, ValueError) as exc:
            log.warning("upload spool: cannot read %s: %s", self.folder / RUN_FILE, exc)
        found: list[SpooledObservation] = []
        for path in sorted(self.folder.iterdir()):
            if path.name.endswith(".tmp"):
                path.unlink(missing_ok=True)  # a write that died before its rename
                continue
            if _OBS_FILE.match(path.name) is None:
                continue
            try:
                obs = decode_observation(path.read_bytes())
            except (OSError, ValueError, KeyError, TypeError) as exc:
                log.warning("upload spool: %s is not intact (%s): kept aside as .bad, not sent", path, exc)
                self.stats.rejected_files += 1
                path.rename(path.with_name(path.name + ".bad"))
                continue
            found.append(obs)
            self._entries[obs.seq] = _Entry(path, path.stat().st_size, set(obs.keys))
        found.sort(key=lambda o: o.seq)
        runs = {o.run for o in found}
        if len(runs) > 1:  # cannot happen with one process per spool; never mix runs in one upload
            raise SpoolError(f"the upload spool {self.folder} holds several runs ({', '.join(sorted(runs))})")
        if found:
            self.run = found[0].run
            recorded = int(run_doc.get("last_seq", 0)) if run_doc.get("run") == self.run else 0
            self.last_seq = max(recorded, found[-1].seq)
            self.stats.recovered = len(found)
            self.stats.recovered_tiles = sum(len(o.keys) for o in found)
        else:
            self.run, self.last_seq = secrets.token_hex(6), 0
            self._write_run()
        return found

    # -- the frame loop's side ---------------------------------------------------------------------
    def add(self, obs: SpooledObservation) -> bool:
        """Keep ``obs`` durably; False (nothing written) when the spool is full."""
        data = encode_observation(obs)
        if len(self._entries) >= self.max_entries or self.bytes + len(data) > self.max_bytes:
            self.stats.refused += 1
            if not self._full_warned:
                log.warning(
                    "upload spool full (%d observations, %d bytes in %s): new frames are not recorded until"
                    " uploads commit",
                    len(self._entries),
                    self.bytes,
                    self.folder,
                )
                self._full_warned = True
            return False
        self._full_warned = False
        path = self.folder / f"obs-{obs.seq:012d}.nmpo"
        write_atomic(path, data, durable=True)
        self._entries[obs.seq] = _Entry(path, len(data), set(obs.keys))
        self.last_seq = max(self.last_seq, obs.seq)
        self.stats.spooled += 1
        return True

    # -- the uploader's side -----------------------------------------------------------------------
    def release(self, seq: int, keys: Iterable[TileKey]) -> None:
        """``keys`` no longer need observation ``seq`` (committed, or refused for good); a file no tile needs goes."""
        entry = self._entries.get(seq)
        if entry is None:
            return
        entry.outstanding.difference_update(keys)
        if entry.outstanding:
            return
        if seq >= max(self._entries):
            self._write_run()  # the highest seq leaves: run.json keeps it, so a restart never reuses it
        del self._entries[seq]
        try:
            entry.path.unlink(missing_ok=True)
            fsync_dir(self.folder)
        except OSError as exc:  # left behind: the next start finds it committed in the log
            log.warning("upload spool: cannot remove %s: %s", entry.path, exc)

    def _write_run(self) -> None:
        state = json.dumps({"run": self.run, "last_seq": self.last_seq}).encode()
        write_atomic(self.folder / RUN_FILE, state, durable=True)

    # -- state ---------------------------------------------------------------------------------------
    @property
    def entries(self) -> int:
        return len(self._entries)

    @property
    def bytes(self) -> int:
        return sum(e.size for e in self._entries.values())

    def pending(self) -> dict[int, frozenset[TileKey]]:
        """Per spooled seq, the tiles it still owes."""
        return {s: frozenset(e.outstanding) for s, e in self._entries.items()}

    def close(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None


def read_spool(folder: Path) -> tuple[str | None, dict[int, frozenset[TileKey]]]:
    """What a spool folder holds, without taking it: its run and, per seq, the tiles owed (for tests, tools)."""
    out: dict[int, frozenset[TileKey]] = {}
    run = None
    if Path(folder).is_dir():
        for path in Path(folder).iterdir():
            if _OBS_FILE.match(path.name):
                obs = decode_observation(path.read_bytes())
                run, out[obs.seq] = obs.run, obs.keys
    return run, out
