"""The nuScenes v1.0 tables the importer reads, validated, with every token reference checked.

A dataroot holds ``<version>/<table>.json`` (a JSON list of records, each with a ``token``) and
``maps/expansion/<location>.json``.  Only the tables that carry cameras, poses and the map are read:
``scene``, ``sample``, ``sample_data``, ``ego_pose``, ``calibrated_sensor``, ``sensor``, ``log``
(and ``map`` when present).  Records are pydantic models in strict mode, so a string where a
number belongs is an error, not a silent conversion; unknown fields are ignored (the devkit adds
some, later dataset versions may too).

Conventions (nuScenes, the same as the project's): ego x forward, y left, z up, origin below the
rear axle; camera x right, y down, z forward; rotations are unit quaternions ``[w, x, y, z]``;
``ego_pose`` is ego → global (the city's map frame, metres), ``calibrated_sensor`` sensor → ego;
timestamps are microseconds.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, TypeVar

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

__all__ = [
    "TABLES",
    "NuScenesFormatError",
    "Tables",
    "load_json_records",
    "quaternion_matrix",
    "matrix_quaternion",
    "transform",
]


class NuScenesFormatError(ValueError):
    """A dataroot that cannot be imported; the message names the file, the record and the field."""


def _finite(v: list[float]) -> list[float]:
    if not all(math.isfinite(x) for x in v):
        raise ValueError("contains NaN or Inf")
    return v


def _unit(q: list[float]) -> list[float]:
    if not 0.5 < math.sqrt(sum(x * x for x in q)) < 1.5:
        raise ValueError(f"quaternion {q} is not (close to) unit length")
    return q


Vec3 = Annotated[list[float], Field(min_length=3, max_length=3), AfterValidator(_finite)]
Quat = Annotated[list[float], Field(min_length=4, max_length=4), AfterValidator(_finite), AfterValidator(_unit)]
Token = Annotated[str, Field(min_length=1)]
Link = str  # a prev/next token: "" at either end of a chain


class Record(BaseModel):
    model_config = ConfigDict(extra="ignore", strict=True, frozen=True)
    token: Token


class SceneRecord(Record):
    log_token: Token
    nbr_samples: int = Field(ge=1)
    first_sample_token: Token
    last_sample_token: Token
    name: Token
    description: str = ""


class SampleRecord(Record):
    timestamp: int
    scene_token: Token
    prev: Link
    next: Link


class SampleDataRecord(Record):
    sample_token: Token
    ego_pose_token: Token
    calibrated_sensor_token: Token
    timestamp: int
    fileformat: str
    is_key_frame: bool
    height: int = Field(ge=0)
    width: int = Field(ge=0)
    filename: str
    prev: Link
    next: Link


class EgoPoseRecord(Record):
    timestamp: int
    translation: Vec3
    rotation: Quat


class CalibratedSensorRecord(Record):
    sensor_token: Token
    translation: Vec3
    rotation: Quat
    camera_intrinsic: list[list[float]]  # 3 × 3 for cameras, [] for other sensors


class SensorRecord(Record):
    channel: Token
    modality: str


class LogRecord(Record):
    logfile: str
    vehicle: str
    date_captured: str
    location: Token


class MapRecord(Record):
    log_tokens: list[Token]
    category: str
    filename: str


TABLES: dict[str, type[Record]] = {
    "scene": SceneRecord,
    "sample": SampleRecord,
    "sample_data": SampleDataRecord,
    "ego_pose": EgoPoseRecord,
    "calibrated_sensor": CalibratedSensorRecord,
    "sensor": SensorRecord,
    "log": LogRecord,
}
"""The tables the importer needs, table name → record model."""

R = TypeVar("R", bound=BaseModel)


def _loc(loc: tuple) -> str:
    return ".".join(str(p) for p in loc) or "<root>"


def load_json_records(path: Path, model: type[R], what: str | None = None) -> list[R]:
    """A JSON list of ``model`` records; errors name ``what`` (default: the path), the record index and the field."""
    what = what or str(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise NuScenesFormatError(f"{what}: missing (a nuScenes table is required here)") from None
    except OSError as exc:
        raise NuScenesFormatError(f"{what}: cannot read: {exc.strerror}") from None
    try:
        doc = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NuScenesFormatError(f"{what}: not valid JSON ({exc})") from None
    return validate_records(doc, model, what)


def validate_records(doc: Any, model: type[R], what: str) -> list[R]:
    """Validate a decoded JSON list of records (see :func:`load_json_records`)."""
    if not isinstance(doc, list):
        raise NuScenesFormatError(f"{what}: must be a JSON list of records, got {type(doc).__name__}")
    try:
        records = TypeAdapter(list[model]).validate_python(doc)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = first["loc"]
        index, field = (loc[0], _loc(loc[1:])) if loc and isinstance(loc[0], int) else ("?", _loc(loc))
        token = doc[index].get("token") if isinstance(index, int) and isinstance(doc[index], dict) else None
        which = f"record {index}" + (f" (token {token!r})" if isinstance(token, str) else "")
        more = f" (and {exc.error_count() - 1} more problems)" if exc.error_count() > 1 else ""
        raise NuScenesFormatError(f"{what}: {which} field {field}: {first['msg']}{more}") from None
    seen: set[str] = set()
    for k, r in enumerate(records):
        token = getattr(r, "token", None)
        if token is not None:
            if token in seen:
                raise NuScenesFormatError(f"{what}: record {k} field token: duplicate token {token!r}")
            seen.add(token)
    return records


@dataclass
class Tables:
    """The validated tables of one dataroot and version, indexed by token."""

    dataroot: Path
    version: str
    records: dict[str, dict[str, Record]]

    @classmethod
    def load(cls, dataroot: str | Path, version: str) -> Tables:
        dataroot = Path(dataroot)
        folder = dataroot / version
        if not folder.is_dir():
            raise NuScenesFormatError(f"{folder}: no such folder (is {dataroot} a nuScenes dataroot of {version}?)")
        records = {}
        for name, model in TABLES.items():
            rows = load_json_records(folder / f"{name}.json", model, f"{version}/{name}.json")
            records[name] = {r.token: r for r in rows}
        tables = cls(dataroot, version, records)
        tables._check_references()
        return tables

    def table(self, name: str) -> list[Any]:
        return list(self.records[name].values())

    def get(self, table: str, token: str, *, referrer: tuple[str, Record, str]) -> Any:
        """The ``table`` record ``token``; a dangling reference names the referring file, record and field."""
        try:
            return self.records[table][token]
        except KeyError:
            src, record, field = referrer
            raise NuScenesFormatError(
                f"{self.version}/{src}.json: record (token {record.token!r}) field {field}: "
                f"no {table} record with token {token!r}"
            ) from None

    def _check_references(self) -> None:
        refs = {
            "scene": (("log_token", "log"), ("first_sample_token", "sample"), ("last_sample_token", "sample")),
            "sample": (("scene_token", "scene"),),
            "sample_data": (
                ("sample_token", "sample"),
                ("ego_pose_token", "ego_pose"),
                ("calibrated_sensor_token", "calibrated_sensor"),
            ),
            "calibrated_sensor": (("sensor_token", "sensor"),),
        }
        for src, fields in refs.items():
            for record in self.records[src].values():
                for field, table in fields:
                    self.get(table, getattr(record, field), referrer=(src, record, field))
        for src in ("sample", "sample_data"):
            for record in self.records[src].values():
                for field in ("prev", "next"):
                    link = getattr(record, field)
                    if link:
                        self.get(src, link, referrer=(src, record, field))


def quaternion_matrix(q: list[float]) -> np.ndarray:
    """``[w, x, y, z]`` (normalised here) → 3 × 3 rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_quaternion(m: np.ndarray) -> list[float]:
    """3 × 3 rotation matrix → ``[w, x, y, z]`` with ``w ≥ 0`` (Shepperd's method: stable for every rotation)."""
    m = np.asarray(m, dtype=np.float64)[:3, :3]
    t = np.trace(m)
    if t > 0:
        s = 2 * math.sqrt(1 + t)
        q = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * math.sqrt(1 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = s / 4
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q) / np.linalg.norm(q)
    return (q if q[0] >= 0 else -q).tolist()


def transform(translation: list[float], rotation: list[float]) -> np.ndarray:
    """4 × 4 homogeneous transform of a nuScenes ``translation`` + ``rotation`` pair."""
    m = np.eye(4)
    m[:3, :3] = quaternion_matrix(rotation)
    m[:3, 3] = translation
    return m
