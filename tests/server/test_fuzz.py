"""Property-based fuzzing of the app's own OpenAPI with schemathesis, in process (ASGI): never a 5xx.

Every operation gets generated requests, valid and invalid by its schema (paths, queries, headers,
JSON bodies).  The batch-write body is binary in the OpenAPI, so here it gets a structured schema —
the header items of ``contract.api.BatchWriteItem`` and a choice of payload and framing — and a
custom serializer frames it as ``contract/wire.py`` does (``NMPB`` | header length | JSON | payloads),
so the fuzzer reaches the batch parser and the per-tile rules rather than only the magic check.

Bounded: ``max_examples`` per operation and no example database, so it runs in seconds in CI.
"""

from __future__ import annotations

import copy
import json
import struct
from typing import Any

import hypothesis
import hypothesis.strategies as st
import numpy as np
import pytest
import schemathesis

from nmp.contract.api import BATCH_MEDIA_TYPE, BatchWriteItem
from nmp.contract.geometry import TileKey
from nmp.contract.wire import BATCH_MAGIC, encode_batch, encode_tile
from nmp.server.app import create_app
from nmp.server.settings import ServerSettings
from nmp.server.storage import MemoryTileStore
from tests.support.store_suite import CONFIG, MAP, tile_bytes

MAX_EXAMPLES = 25  # per operation: ~15 operations, a few seconds in all on 2 cores

settings = ServerSettings(
    backend="memory", auth=False, max_body_bytes=64 * 1024, max_json_body_bytes=16 * 1024, max_batch_tiles=16
)
store = MemoryTileStore()
for map_id in (MAP, "berlin-se"):  # "berlin-se": the OpenAPI example of map_id, which explicit cases use
    store.create_map(map_id, CONFIG)
    for i in range(3):
        store.put(map_id, TileKey(i, -i), tile_bytes(i), if_none_match=True)
app = create_app(settings, store=store)

_PAYLOADS = {
    "tile": lambda: tile_bytes(1.5),
    "nan": lambda: encode_tile(np.full(CONFIG.grid().tile_shape, np.nan, dtype=np.float16)),
    "short": lambda: tile_bytes(1)[:-2],
    "empty": lambda: b"",
}


def _batch_schema() -> dict:
    """What the batch serializer takes: header items (``length`` is the payload's) and how to frame them."""
    item = BatchWriteItem.model_json_schema()
    item["properties"].pop("length", None)
    item["required"] = [r for r in item.get("required", []) if r != "length"]
    item["properties"]["payload"] = {"enum": list(_PAYLOADS)}
    return {
        "type": "object",
        "required": ["tiles", "framing"],
        "properties": {
            "tiles": {"type": "array", "maxItems": 4, "items": item},
            "framing": {"enum": ["ok", "ok", "ok", "truncated", "bad_magic", "long_header", "extra_bytes"]},
        },
    }


def _openapi() -> dict:
    raw = copy.deepcopy(app.openapi())
    body = raw["paths"]["/v1/maps/{map_id}/tiles:write"]["post"]["requestBody"]["content"]
    body[BATCH_MEDIA_TYPE] = {"schema": _batch_schema()}
    return raw


@schemathesis.serializer(BATCH_MEDIA_TYPE)
def _frame_batch(ctx: Any, value: Any) -> bytes:
    """The structured value of :func:`_batch_schema` (or anything a negative case made of it) as a batch body."""
    if not isinstance(value, dict) or not isinstance(value.get("tiles"), list):
        return json.dumps(value).encode()  # not our shape at all: let the server say so
    items, payloads = [], []
    for item in value["tiles"]:
        if not isinstance(item, dict):
            items.append(item)
            payloads.append(b"")
            continue
        item = dict(item)
        kind = item.pop("payload", "tile")
        make = _PAYLOADS.get(kind, _PAYLOADS["tile"]) if isinstance(kind, str) else _PAYLOADS["empty"]
        items.append(item)
        payloads.append(make())
    try:
        body = encode_batch(items, payloads)
    except (TypeError, ValueError):
        header = json.dumps({"tiles": items}).encode()
        body = BATCH_MAGIC + struct.pack("<I", len(header)) + header
    framing = value.get("framing")
    if framing == "truncated":
        return body[: max(8, len(body) - 7)]
    if framing == "bad_magic":
        return b"NMPX" + body[4:]
    if framing == "long_header":
        return body[:4] + struct.pack("<I", len(body)) + body[8:]
    if framing == "extra_bytes":
        return body + b"\0\0\0"
    return body


schema = schemathesis.openapi.from_dict(_openapi())
schema.app = app


@schema.hook
def flatmap_path_parameters(context: Any, path_parameters: dict[str, Any]) -> Any:
    """Half of the cases address the map that exists, and tiles near the origin, so they get past the 404s."""
    params = dict(path_parameters or {})
    real = dict(params)
    if "map_id" in real:
        real["map_id"] = MAP
    for axis in ("tx", "ty"):
        if isinstance(real.get(axis), int):
            real[axis] = real[axis] % 7 - 3
    return st.sampled_from([params, real])


@schema.hook
def flatmap_headers(context: Any, headers: dict[str, Any] | None) -> Any:
    """Half of the cases without the free-text id headers, whose random values would stop most writes at 400."""
    kept = {k: v for k, v in (headers or {}).items() if k.lower() not in _ID_HEADERS}
    return st.sampled_from([headers, kept])


_ID_HEADERS = {"x-nmp-writer", "x-nmp-observations", "idempotency-key", "authorization"}


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@schema.parametrize()
@hypothesis.settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    derandomize=True,  # the same cases on every run: CI is not a lottery
    database=None,
    suppress_health_check=list(hypothesis.HealthCheck),
)
def test_no_input_makes_a_5xx(case: Any) -> None:
    response = case.call()
    assert response.status_code < 500, f"{case.method} {case.formatted_path}: {response.status_code} {response.text}"
    if response.status_code >= 400 and case.method != "HEAD":  # a HEAD answer has no body
        body = response.json()  # every error is our JSON and says what was wrong
        assert isinstance(body, dict) and body.get("error") and body.get("detail"), body
