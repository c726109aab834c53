"""The HTTP tile client: the REST contract (``contract.api``) spoken over an injected ``httpx.AsyncClient``.

Unit tests pass an ``httpx.AsyncClient(transport=httpx.MockTransport(...))``; the vehicle passes a
real one.  Transport failures, 5xx and 429 become :class:`ServerUnavailable`, other 4xx
:class:`RequestRejected`, so callers only handle the client's own errors.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import httpx
import numpy as np

from nmp.client.errors import MapConfigMismatch, RequestRejected, ServerUnavailable
from nmp.contract import api, wire
from nmp.contract.geometry import GridSpec, TileKey

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FetchedTile:
    """A tile as the server holds it: ``etag`` None and ``tile`` None when it was never written."""

    key: TileKey
    etag: str | None
    tile: np.ndarray | None
    not_modified: bool = False


@dataclass(frozen=True)
class TileWrite:
    """One conditional write: ``base_etag`` None means create-only (``If-None-Match: *``).

    ``observations`` (``"<run>:<ranges>"``, ``contract.observations``) names the writer's
    observations the bytes add on top of ``base_etag``; the server records it in the commit.
    """

    key: TileKey
    tile: np.ndarray
    base_etag: str | None
    idempotency_key: str | None = None
    observations: str | None = None
    # A tile delta (contract/wire.py) that makes ``tile`` of the ``base_etag`` version: sent instead of ``tile``.
    delta: bytes | None = None


@dataclass
class KindTraffic:
    """Body bytes and requests of one kind of request (``read``, ``write``, ``commits``, ``map``, ``audit``)."""

    up: int = 0
    down: int = 0
    requests: int = 0


@dataclass
class Traffic:
    """Bytes on the wire (bodies), requests and outcomes, for the replay summary."""

    bytes_down: int = 0
    bytes_up: int = 0
    requests: int = 0
    tiles_read: int = 0  # batch-read items that came with bytes (200)
    tiles_not_modified: int = 0  # batch-read items answered 304: a held tile revalidated, no bytes
    tiles_written: int = 0
    deltas_written: int = 0  # of tiles_written, those sent as a delta
    conflicts: int = 0
    acked_etags: list[str] = field(default_factory=list)
    by_kind: dict[str, KindTraffic] = field(default_factory=dict)

    def count(self, kind: str, up: int, down: int) -> None:
        k = self.by_kind.setdefault(kind, KindTraffic())
        k.up, k.down, k.requests = k.up + up, k.down + down, k.requests + 1
        self.bytes_up, self.bytes_down, self.requests = self.bytes_up + up, self.bytes_down + down, self.requests + 1


def _error_detail(resp: httpx.Response) -> str:
    try:
        return api.ErrorBody.model_validate_json(resp.content).detail
    except ValueError:
        return resp.text[:200]


def _route_missing(resp: httpx.Response) -> bool:
    """Whether ``resp`` says the server has no such route (404 other than ``map_not_found``, or 405)."""
    if resp.status_code == 405:
        return True
    if resp.status_code != 404:
        return False
    try:
        return api.ErrorBody.model_validate_json(resp.content).error != "map_not_found"
    except ValueError:
        return True  # not our JSON error at all (a proxy's page): no such route behind it


class TileClient:
    """Tile access for one map layer."""

    def __init__(
        self,
        http: httpx.AsyncClient,
        map_id: str,
        grid: GridSpec,
        *,
        writer: str = "anonymous",
        model_id: str | None = None,
        token: str | None = None,
        compress_writes: bool = False,
        freshness: Literal["batch", "heads"] = "batch",
    ) -> None:
        """``freshness``: how :meth:`fetch` learns which tiles changed — ``"batch"``: one batch read that
        carries the held ETags (304 items); ``"heads"``: one ``…/heads`` request for the ETags of the
        whole area, then only the changed tiles, each from its immutable version URL (a front's or a
        bucket's, where the server names one: no app in the way)."""
        self.http = http
        self.map_id = map_id
        self.grid = grid
        self.writer = writer  # what the server records only when it runs without auth; else the token's subject
        self.token = token  # bearer token (nmp-server token issue); None: whatever ``http`` sends
        self.model_id = model_id  # which model's features the layer holds (None: not checked)
        self.compress_writes = compress_writes  # send batch writes with Content-Encoding: zstd
        self.freshness = freshness
        self.traffic = Traffic()
        self.outages = 0  # failed requests (connection errors, 5xx), whoever made them

    async def _request(self, method: str, url: str, *, kind: str, own: bool = True, **kw) -> httpx.Response:
        """``own=False``: a URL of another origin (a presigned bucket URL): neither our token nor writer id go."""
        headers = {api.WRITER_HEADER: self.writer, **kw.pop("headers", {})} if own else kw.pop("headers", {})
        if self.token is not None and own:
            headers["Authorization"] = f"Bearer {self.token}"
        try:
            resp = await self.http.request(method, url, headers=headers, **kw)
        except httpx.TransportError as exc:
            self.outages += 1
            self.traffic.count(kind, len(kw.get("content") or b""), 0)  # sent (perhaps in part), no answer
            raise ServerUnavailable(f"{method} {url}: {exc.__class__.__name__}: {exc}") from exc
        # Bodies on the wire: what was sent (after any zstd), what arrived (before zstd decoding).
        self.traffic.count(kind, len(kw.get("content") or b""), resp.num_bytes_downloaded)
        if resp.status_code >= 500 or resp.status_code == 429:  # 429: rate-limited, so back off and retry too
            self.outages += 1
            raise ServerUnavailable(f"{method} {url}: HTTP {resp.status_code}: {_error_detail(resp)}")
        return resp

    async def ensure_map(self) -> api.MapInfo:
        """Create the map layer for this grid and model (a no-op when it exists with the same ones)."""
        g = self.grid
        config = api.MapConfig(
            resolution_m=g.resolution_m, tile_cells=g.tile_cells, channels=g.channels, model=self.model_id
        )
        body = config.model_dump_json().encode()
        resp = await self._request(
            "PUT", api.map_path(self.map_id), kind="map", content=body, headers={"Content-Type": "application/json"}
        )
        if resp.status_code == 409:
            raise MapConfigMismatch(
                409,
                f"map {self.map_id!r} exists with another grid or model: {_error_detail(resp)} (a prior only"
                " means something to the model that wrote it: use a fresh store or map id for this model)",
            )
        if resp.status_code not in (200, 201):
            raise RequestRejected(resp.status_code, _error_detail(resp))
        return await self.map_info()

    async def map_info(self) -> api.MapInfo:
        resp = await self._request("GET", api.map_path(self.map_id), kind="map")
        if resp.status_code != 200:
            raise RequestRejected(resp.status_code, _error_detail(resp))
        return api.MapInfo.model_validate_json(resp.content)

    async def read(
        self, keys: Sequence[TileKey], known: dict[TileKey, str] | None = None
    ) -> dict[TileKey, FetchedTile]:
        """Fetch many tiles in one round trip; tiles whose ETag is in ``known`` come back ``not_modified``."""
        if not keys:
            return {}
        known = known or {}
        req = api.BatchReadRequest(
            tiles=[api.BatchReadTile(tx=k.tx, ty=k.ty, if_none_match=known.get(k)) for k in keys]
        )
        body = req.model_dump_json().encode()
        resp = await self._request(
            "POST",
            api.batch_read_path(self.map_id),
            kind="read",
            content=body,
            headers={"Content-Type": "application/json"},
        )
        if resp.status_code != 200:
            raise RequestRejected(resp.status_code, _error_detail(resp))
        items, payloads = wire.decode_batch(resp.content)
        out: dict[TileKey, FetchedTile] = {}
        for raw, payload in zip(items, payloads):
            item = api.BatchReadItem.model_validate(raw)
            key = TileKey(item.tx, item.ty)
            if item.status == 200:
                out[key] = FetchedTile(key, item.etag, wire.decode_tile(payload, self.grid).copy())
                self.traffic.tiles_read += 1
            elif item.status == 304:
                out[key] = FetchedTile(key, item.etag, None, not_modified=True)
                self.traffic.tiles_not_modified += 1
            else:
                out[key] = FetchedTile(key, None, None)
        return out

    async def fetch(
        self, keys: Sequence[TileKey], known: dict[TileKey, str] | None = None
    ) -> dict[TileKey, FetchedTile]:
        """:meth:`read`, or the heads way (:attr:`freshness`): one request for the area's ETags, then
        only the tiles whose ETag is not in ``known``, by immutable URL, in parallel.

        A server without the heads request (an older one: 404 that is not ``map_not_found``, or 405)
        turns this client to ``"batch"`` for good; a version dropped between the heads answer and its
        GET (404: newer writes pushed it out of the kept history) is read by the batch read instead."""
        if self.freshness == "batch" or not keys:
            return await self.read(keys, known)
        known = known or {}
        heads = await self.heads(keys)
        if heads is None:
            return await self.read(keys, known)
        out: dict[TileKey, FetchedTile] = {}
        changed: list[api.TileHeadEntry] = []
        for k in keys:
            head = heads.get(k)
            if head is None:
                out[k] = FetchedTile(k, None, None)  # never written: the empty prior, nothing to fetch
            elif known.get(k) == head.etag:
                out[k] = FetchedTile(k, head.etag, None, not_modified=True)
                self.traffic.tiles_not_modified += 1
            else:
                changed.append(head)
        tiles = await asyncio.gather(*(self.fetch_version(h) for h in changed), return_exceptions=True)
        gone: list[TileKey] = []
        for h, tile in zip(changed, tiles):
            key = TileKey(h.tx, h.ty)
            if isinstance(tile, RequestRejected) and tile.status == 404:
                gone.append(key)
            elif isinstance(tile, BaseException):
                raise tile
            else:
                out[key] = FetchedTile(key, h.etag, tile)
                self.traffic.tiles_read += 1
        if gone:
            out.update(await self.read(gone, known))
        return out

    async def heads(self, keys: Sequence[TileKey]) -> dict[TileKey, api.TileHeadEntry] | None:
        """The current version of every stored tile among ``keys`` (absent: never written), one request
        per :data:`~contract.api.MAX_HEADS_TILES` tiles.  None: the server has no heads request (then
        :attr:`freshness` becomes ``"batch"``)."""
        out: dict[TileKey, api.TileHeadEntry] = {}
        unique = list(dict.fromkeys(keys))
        for i in range(0, len(unique), api.MAX_HEADS_TILES):
            part = unique[i : i + api.MAX_HEADS_TILES]
            body = api.HeadsRequest(tiles=[api.BatchReadTile(tx=k.tx, ty=k.ty) for k in part]).model_dump_json()
            resp = await self._request(
                "POST",
                api.heads_path(self.map_id),
                kind="heads",
                content=body.encode(),
                headers={"Content-Type": "application/json"},
            )
            if _route_missing(resp):
                log.info("%s has no heads request (an older server): freshness by batch read", self.http.base_url)
                self.freshness = "batch"
                return None
            if resp.status_code != 200:
                raise RequestRejected(resp.status_code, _error_detail(resp))
            for entry in api.TileHeads.model_validate_json(resp.content).tiles:
                out[TileKey(entry.tx, entry.ty)] = entry
        return out

    async def fetch_version(self, head: api.TileHeadEntry) -> np.ndarray:
        """One version's payload from its immutable URL, checked against its SHA-256."""
        url = httpx.URL(head.url)
        foreign = url.is_absolute_url and (url.scheme, url.host, url.port) != (
            self.http.base_url.scheme,
            self.http.base_url.host,
            self.http.base_url.port,
        )
        # A presigned bucket (or CDN) URL carries its own authority: our token is not sent there.
        resp = await self._request(
            "GET", head.url, kind="read", own=not foreign, headers={"Accept-Encoding": "identity"}
        )
        if resp.status_code != 200:
            raise RequestRejected(resp.status_code, _error_detail(resp))
        if hashlib.sha256(resp.content).hexdigest() != head.sha256:
            self.outages += 1  # a corrupt copy on the way: not a tile to use, try again later
            raise ServerUnavailable(f"GET {head.url}: the bytes do not hash to the version's SHA-256")
        return wire.decode_tile(resp.content, self.grid).copy()

    async def write(self, writes: Sequence[TileWrite]) -> dict[TileKey, api.BatchWriteResult]:
        """Conditionally write many tiles in one round trip; each tile succeeds or fails on its own."""
        if not writes:
            return {}
        items, payloads = [], []
        for w in writes:
            item = api.BatchWriteItem(
                tx=w.key.tx,
                ty=w.key.ty,
                if_match=w.base_etag,
                if_none_match=None if w.base_etag is not None else "*",
                idempotency_key=w.idempotency_key,
                observations=w.observations,
                payload="tile" if w.delta is None else "delta",
                length=0,
            ).model_dump(exclude={"length"})
            items.append(item)
            payloads.append(wire.encode_tile(w.tile) if w.delta is None else w.delta)
        body = wire.encode_batch(items, payloads)
        headers = {"Content-Type": api.BATCH_MEDIA_TYPE}
        if self.compress_writes:
            body, headers["Content-Encoding"] = wire.compress(body), "zstd"
        resp = await self._request(
            "POST", api.batch_write_path(self.map_id), kind="write", content=body, headers=headers
        )
        if resp.status_code != 200:
            raise RequestRejected(resp.status_code, _error_detail(resp))
        results = api.BatchWriteResponse.model_validate_json(resp.content).tiles
        out = {TileKey(r.tx, r.ty): r for r in results}
        deltas = {w.key for w in writes if w.delta is not None}
        for r in results:
            if r.status in (200, 201):
                self.traffic.tiles_written += 1
                self.traffic.deltas_written += TileKey(r.tx, r.ty) in deltas
                self.traffic.acked_etags.append(r.etag or "")
            elif r.status == 412:
                self.traffic.conflicts += 1
        return out

    async def commits(self, key: TileKey | None = None, *, run: str | None = None) -> list[api.Commit]:
        """The whole commit log of this map (optionally of one tile, or of one vehicle run), following pages."""
        params: dict[str, int | str] = {} if key is None else {"tx": key.tx, "ty": key.ty}
        if run is not None:
            params["run"] = run
        out: list[api.Commit] = []
        after: int | None = 0
        while after is not None:
            resp = await self._request(
                "GET", api.commits_path(self.map_id), kind="commits", params={**params, "after": after}
            )
            if resp.status_code != 200:
                raise RequestRejected(resp.status_code, _error_detail(resp))
            page = api.CommitLog.model_validate_json(resp.content)
            out.extend(page.commits)
            after = page.next_after
        return out

    async def listing(self) -> list[api.TileEntry]:
        resp = await self._request("GET", api.tiles_path(self.map_id), kind="audit")
        if resp.status_code != 200:
            raise RequestRejected(resp.status_code, _error_detail(resp))
        return api.TileListing.model_validate_json(resp.content).tiles

    async def get_bytes(self, key: TileKey) -> tuple[bytes, str] | None:
        """Raw stored bytes and ETag of one tile (None if never written) — for audits."""
        # identity: a zstd-encoded response is another representation, with its own ETag (RFC 9110 §8.8.3)
        resp = await self._request(
            "GET",
            api.tile_path(self.map_id, key),
            kind="audit",
            headers={"Accept-Encoding": "identity"},
            follow_redirects=True,  # a server with a front answers 307 to the version's immutable URL
        )
        if resp.status_code == 404:
            return None
        if resp.status_code != 200:
            raise RequestRejected(resp.status_code, _error_detail(resp))
        # The tile's ETag is the server's: a bucket that a 307 led to names its object with its own.
        return resp.content, (resp.history[0] if resp.history else resp).headers["ETag"]
