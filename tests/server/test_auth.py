"""Who may read and write: tokens, scopes, revocation, browser writes, quarantine.

In-process through httpx's ASGI transport; a few tests run a real server and the ``nmp-server``
commands (``test_cli_*``).
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import os
import stat
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import httpx
import jwt
import numpy as np
import pytest

from nmp.contract.api import (
    BATCH_MEDIA_TYPE,
    QUARANTINE_PATH,
    REVOCATIONS_PATH,
    TILE_MEDIA_TYPE,
    WRITER_HEADER,
    CommitLog,
    QuarantineReport,
    batch_read_path,
    batch_write_path,
    commits_path,
    map_path,
    tile_path,
    tiles_path,
)
from nmp.contract.geometry import TileKey
from nmp.contract.tokens import generate_key_pair, mint_token
from nmp.contract.wire import encode_batch, encode_tile
from nmp.server.app import create_app
from nmp.server.auth import admin_access, read_access, write_access
from nmp.server.routes import admin, maps, tiles
from nmp.server.settings import ServerSettings
from nmp.server.storage import MemoryTileStore, TileStore, ZarrTileStore
from tests.support import LiveServer
from tests.support.auth import TEST_PUBLIC_KEY, TEST_SIGNING_KEY, auth_settings, bearer, token
from tests.support.store_suite import CONFIG, MAP, tile_bytes

KEY = TileKey(1, 2)
URL = tile_path(MAP, KEY)
OCTETS = {"Content-Type": TILE_MEDIA_TYPE}
IDENTITY = {"Accept-Encoding": "identity"}

Factory = Callable[..., httpx.AsyncClient]


@pytest.fixture
def store() -> MemoryTileStore:
    s = MemoryTileStore(history_versions=3)
    s.create_map(MAP, CONFIG)
    return s


@pytest.fixture
async def make_client(store: MemoryTileStore, tmp_path: Path) -> AsyncIterator[Factory]:
    """``make_client(**settings)`` → an httpx client of an app over ``store`` (tokens required by default)."""
    clients: list[httpx.AsyncClient] = []

    def make(*, tile_store: TileStore | None = None, **overrides) -> httpx.AsyncClient:
        settings = ServerSettings(backend="memory", **{**auth_settings(tmp_path / "revoked.json"), **overrides})
        app = create_app(settings, store=tile_store or store)
        client = httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://nmp.test")
        clients.append(client)
        return client

    yield make
    for c in clients:
        await c.aclose()


@pytest.fixture
def client(make_client: Factory) -> httpx.AsyncClient:
    return make_client()


def assert_refused(r: httpx.Response, status: int, code: str | None = None) -> dict:
    assert r.status_code == status, r.text
    body = r.json()
    if code is not None:
        assert body["error"] == code, body
    return body


def assert_401(r: httpx.Response, *, invalid_token: bool = True) -> None:
    assert_refused(r, 401, "unauthorized")
    challenge = r.headers["WWW-Authenticate"]
    assert challenge.startswith('Bearer realm="nmp"')
    assert ('error="invalid_token"' in challenge) == invalid_token


async def put_tile(client: httpx.AsyncClient, value: float, headers: dict[str, str], url: str = URL) -> httpx.Response:
    return await client.put(url, content=tile_bytes(value), headers={**OCTETS, **headers})


async def create(client: httpx.AsyncClient, subject: str, value: float = 1.0, url: str = URL) -> str:
    r = await put_tile(client, value, {"If-None-Match": "*", **bearer(subject, "write")}, url)
    assert r.status_code == 201, r.text
    return r.headers["ETag"]


def batch(value: float = 1.0) -> bytes:
    return encode_batch([{"tx": 5, "ty": 5, "if_none_match": "*"}], [tile_bytes(value)])


# -- tokens --------------------------------------------------------------------------------------


async def test_writes_without_a_token_are_401(client: httpx.AsyncClient, store: MemoryTileStore) -> None:
    assert_401(await put_tile(client, 1, {"If-None-Match": "*"}), invalid_token=False)
    r = await client.post(batch_write_path(MAP), content=batch(), headers={"Content-Type": BATCH_MEDIA_TYPE})
    assert_401(r, invalid_token=False)
    assert_401(await client.put(map_path("other"), json=CONFIG.model_dump()), invalid_token=False)
    assert store.commits(MAP) == [] and store.map_ids() == [MAP]


async def test_a_read_token_may_read_but_not_write(client: httpx.AsyncClient, store: MemoryTileStore) -> None:
    etag = await create(client, "car-1")
    reader = bearer("dashboard", "read")
    assert (await client.get(URL, headers={**reader, **IDENTITY})).content == tile_bytes(1)
    for headers in ({"If-Match": etag}, {"If-Match": "*"}, {"If-None-Match": "*"}):  # If-Match: * is a write too
        r = await put_tile(client, 2, {**headers, **reader})
        assert_refused(r, 403, "insufficient_scope")
        assert r.headers["WWW-Authenticate"] == 'Bearer realm="nmp", error="insufficient_scope", scope="write"'
    r = await client.post(batch_write_path(MAP), content=batch(), headers={"Content-Type": BATCH_MEDIA_TYPE, **reader})
    assert_refused(r, 403, "insufficient_scope")
    assert [c.etag for c in store.commits(MAP)] == [etag]


@pytest.mark.parametrize(
    "authorization",
    ["garbage", "Bearer", "Bearer not.a.jwt", "Basic dXNlcjpwYXNz", "Bearer a b", f"Token {token()}"],
)
async def test_a_garbage_authorization_header_is_401_even_where_reads_are_open(
    make_client: Factory, authorization: str
) -> None:
    for client in (make_client(), make_client(auth_reads="open")):
        assert_401(await client.get(tiles_path(MAP), headers={"Authorization": authorization}))
        assert_401(await put_tile(client, 1, {"If-None-Match": "*", "Authorization": authorization}))


def _forge(claims: dict, *, key: bytes | str, algorithm: str, kid: str | None = None) -> str:
    return jwt.encode(claims, key, algorithm=algorithm, headers={"kid": kid} if kid else None)


def _claims(**over) -> dict:
    now = time.time()
    return {
        "iss": "nmp-server",
        "aud": "nmp-tile-service",
        "sub": "mallory",
        "scope": "admin",
        "jti": "f" * 32,
        "iat": now,
        "exp": now + 600,
    } | over


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def _unsigned(claims: dict) -> str:
    return f"{_b64(json.dumps({'alg': 'none', 'typ': 'JWT'}).encode())}.{_b64(json.dumps(claims).encode())}."


def _hmac_with_public_key(claims: dict) -> str:
    """The algorithm-confusion attack: HS256 keyed with the (public) verification key's PEM."""
    signing_input = f"{_b64(json.dumps({'alg': 'HS256', 'typ': 'JWT'}).encode())}.{_b64(json.dumps(claims).encode())}"
    mac = hmac.new(TEST_PUBLIC_KEY, signing_input.encode(), hashlib.sha256).digest()
    return f"{signing_input}.{_b64(mac)}"


async def test_forged_expired_and_foreign_tokens_are_401(client: httpx.AsyncClient, store: MemoryTileStore) -> None:
    other_private, _ = generate_key_pair()
    genuine = jwt.decode(token(), options={"verify_signature": False})
    genuine_kid = jwt.get_unverified_header(token())["kid"]
    forged = [
        mint_token(other_private, subject="mallory", scopes="admin").token,  # another key
        _forge(_claims(), key=other_private, algorithm="EdDSA", kid=genuine_kid),  # another key, our kid
        _unsigned(_claims()),  # alg "none"
        _hmac_with_public_key(_claims()),
        token(ttl_s=600, now=time.time() - 7200),  # expired an hour and more ago
        token(audience="another-service"),
        _forge(_claims(iss="someone-else"), key=TEST_SIGNING_KEY, algorithm="EdDSA"),
        _forge({k: v for k, v in _claims().items() if k != "exp"}, key=TEST_SIGNING_KEY, algorithm="EdDSA"),
        _forge(_claims(scope="root"), key=TEST_SIGNING_KEY, algorithm="EdDSA"),
        _forge(_claims(sub="quarantine:mallory"), key=TEST_SIGNING_KEY, algorithm="EdDSA"),  # reserved subject
        token()[:-4] + ("AAAA" if not token().endswith("AAAA") else "BBBB"),  # signature tampered
    ]
    assert genuine["sub"] == "test-admin"
    for bad in forged:
        assert_401(await put_tile(client, 1, {"If-None-Match": "*", "Authorization": f"Bearer {bad}"}))
        assert_401(await client.get(tiles_path(MAP), headers={"Authorization": f"Bearer {bad}"}))
    assert store.commits(MAP) == []
    # the same claims, properly signed, do work
    good = _forge(_claims(), key=TEST_SIGNING_KEY, algorithm="EdDSA", kid=genuine_kid)
    r = await put_tile(client, 1, {"If-None-Match": "*", "Authorization": f"Bearer {good}"})
    assert r.status_code == 201


async def test_the_expiry_message_says_so(client: httpx.AsyncClient) -> None:
    r = await client.get(tiles_path(MAP), headers=bearer(ttl_s=60, now=time.time() - 3600))
    assert_401(r)
    assert "expired" in r.json()["detail"]


async def test_revoked_tokens_are_401(make_client: Factory, store: MemoryTileStore) -> None:
    client = make_client(auth_leeway_s=0.5)  # the clock-skew allowance a re-enrolment must wait out
    victim = mint_token(TEST_SIGNING_KEY, subject="car-1", scopes="write")
    other = mint_token(TEST_SIGNING_KEY, subject="car-1", scopes="write")
    admin_headers = {**bearer(), "Content-Type": "application/json"}
    r = await client.post(REVOCATIONS_PATH, json={"jti": victim.jti, "reason": "lost"}, headers=admin_headers)
    assert r.status_code == 200 and [t["jti"] for t in r.json()["tokens"]] == [victim.jti]
    r = await put_tile(client, 1, {"If-None-Match": "*", "Authorization": f"Bearer {victim.token}"})
    assert_401(r)
    assert "revoked" in r.json()["detail"]
    assert (
        await put_tile(client, 1, {"If-None-Match": "*", "Authorization": f"Bearer {other.token}"})
    ).status_code == 201
    # a subject: every token issued until now, and only those
    await client.post(REVOCATIONS_PATH, json={"subject": "car-1"}, headers=admin_headers)
    assert_401(await client.get(tiles_path(MAP), headers={"Authorization": f"Bearer {other.token}"}))
    assert_401(await client.get(tiles_path(MAP), headers=bearer("car-1", "write")))  # within the skew allowance
    time.sleep(0.6)
    fresh = bearer("car-1", "write")  # re-enrolled after the revocation
    assert (await client.get(tiles_path(MAP), headers=fresh)).status_code == 200
    assert [c.writer for c in store.commits(MAP)] == ["car-1"]


async def test_a_revocation_reaches_another_replica_through_the_shared_file(make_client: Factory) -> None:
    one, two = make_client(), make_client()  # two apps, each with its own verifier, one revocation file
    victim = mint_token(TEST_SIGNING_KEY, subject="car-9", scopes="read")
    headers = {"Authorization": f"Bearer {victim.token}"}
    assert (await two.get(tiles_path(MAP), headers=headers)).status_code == 200
    r = await one.post(
        REVOCATIONS_PATH, json={"jti": victim.jti}, headers={**bearer(), "Content-Type": "application/json"}
    )
    assert r.status_code == 200
    assert_401(await one.get(tiles_path(MAP), headers=headers))  # at once where it was revoked
    deadline = time.monotonic() + 3
    while (await two.get(tiles_path(MAP), headers=headers)).status_code == 200:  # within the reload interval
        assert time.monotonic() < deadline, "the other replica never saw the revocation"
        time.sleep(0.1)


async def test_the_commit_log_records_the_token_subject_not_the_claimed_writer(
    client: httpx.AsyncClient, store: MemoryTileStore
) -> None:
    r = await put_tile(client, 1, {"If-None-Match": "*", WRITER_HEADER: "vehicle-99", **bearer("vehicle-07", "write")})
    assert r.status_code == 201
    items = [{"tx": 5, "ty": 5, "if_none_match": "*"}]
    r = await client.post(
        batch_write_path(MAP),
        content=encode_batch(items, [tile_bytes(2)]),
        headers={"Content-Type": BATCH_MEDIA_TYPE, WRITER_HEADER: "vehicle-99", **bearer("vehicle-07", "write")},
    )
    assert r.json()["tiles"][0]["status"] == 201
    log = CommitLog.model_validate((await client.get(commits_path(MAP), headers=bearer())).json())
    assert [c.writer for c in log.commits] == ["vehicle-07", "vehicle-07"]


async def test_with_auth_off_no_token_is_needed_and_the_header_names_the_writer(
    make_client: Factory, store: MemoryTileStore
) -> None:
    client = make_client(auth=False)
    r = await put_tile(client, 1, {"If-None-Match": "*", WRITER_HEADER: "car-7"})
    assert r.status_code == 201
    assert store.commits(MAP)[0].writer == "car-7"
    assert (await client.get(URL, headers=IDENTITY)).status_code == 200
    # browser-made writes are still refused
    assert_refused(await put_tile(client, 2, {"If-Match": "*", "Origin": "https://evil.example"}), 403)
    r = await client.put(URL, content=tile_bytes(2), headers={"If-Match": "*", "Content-Type": "text/plain"})
    assert_refused(r, 415)
    assert len(store.commits(MAP)) == 1


async def test_reads_need_a_token_unless_open(make_client: Factory) -> None:
    gated, open_ = make_client(), make_client(auth_reads="open")
    for path in (tiles_path(MAP), map_path(MAP), "/v1/maps", commits_path(MAP), URL):
        assert_401(await gated.get(path), invalid_token=False)
        assert (await open_.get(path)).status_code in (200, 404)
    assert_401(await gated.post(batch_read_path(MAP), json={"tiles": [{"tx": 0, "ty": 0}]}), invalid_token=False)
    assert (await open_.post(batch_read_path(MAP), json={"tiles": [{"tx": 0, "ty": 0}]})).status_code == 200
    assert (await gated.get(tiles_path(MAP), headers=bearer("dashboard", "read"))).status_code == 200
    assert_401(
        await open_.put(URL, content=tile_bytes(1), headers={"If-None-Match": "*", **OCTETS}), invalid_token=False
    )
    for client in (gated, open_):  # liveness and metrics never need one
        assert (await client.get("/healthz")).status_code == 200
        assert (await client.get("/metrics")).status_code == 200


async def test_admin_endpoints_need_admin_scope(client: httpx.AsyncClient) -> None:
    for scope in ("read", "write"):
        assert_refused(await client.get(REVOCATIONS_PATH, headers=bearer("car-1", scope)), 403, "insufficient_scope")
        r = await client.post(
            QUARANTINE_PATH,
            json={"subject": "car-2"},
            headers={**bearer("car-1", scope), "Content-Type": "application/json"},
        )
        assert_refused(r, 403, "insufficient_scope")
    assert_401(await client.get(REVOCATIONS_PATH), invalid_token=False)
    assert (await client.get(REVOCATIONS_PATH, headers=bearer())).json() == {"tokens": [], "subjects": []}


def test_an_unreadable_revocation_list_stops_the_server_from_starting(tmp_path: Path, store: MemoryTileStore) -> None:
    """Failing open would let every revoked token back in."""
    revoked = tmp_path / "revoked.json"
    revoked.write_text("{not json")
    with pytest.raises(RuntimeError, match="revocation list"):
        create_app(ServerSettings(backend="memory", **auth_settings(revoked)), store=store)


def test_every_v1_route_declares_its_access() -> None:
    """A route added without read_access / write_access / admin_access would be open to anyone."""
    levels = {read_access: "read", write_access: "write", admin_access: "admin"}
    seen = 0
    for router in (maps.router, tiles.router, admin.router):
        for route in router.routes:
            calls = {d.call for d in route.dependant.dependencies} | {d.dependency for d in router.dependencies}
            declared = {levels[c] for c in calls if c in levels}
            assert len(declared) == 1, (route.path, route.methods, declared)
            (level,) = declared
            writes = route.methods & {"PUT", "POST"} and not route.path.endswith("tiles:read")
            assert level == ("admin" if router is admin.router else "write" if writes else "read"), route.path
            seen += 1
    assert seen >= 11


# -- browser-made writes -------------------------------------------------------------------------


async def test_a_write_from_a_foreign_origin_is_403(client: httpx.AsyncClient, store: MemoryTileStore) -> None:
    writer = bearer("car-1", "write")
    for origin in ("https://evil.example", "null", "http://nmp.test.evil.example", "http://127.0.0.1:9"):
        r = await put_tile(client, 1, {"If-None-Match": "*", "Origin": origin, **writer})
        assert_refused(r, 403, "forbidden_origin")
        r = await client.post(
            batch_write_path(MAP),
            content=batch(),
            headers={"Content-Type": BATCH_MEDIA_TYPE, "Origin": origin, **writer},
        )
        assert_refused(r, 403, "forbidden_origin")
    assert store.commits(MAP) == []
    # the server's own origin (its /docs page) is not foreign
    assert (await put_tile(client, 1, {"If-None-Match": "*", "Origin": "http://nmp.test", **writer})).status_code == 201


@pytest.mark.parametrize(
    "content_type",
    [None, "text/plain", "text/plain;charset=UTF-8", "application/x-www-form-urlencoded", "multipart/form-data; b=x"],
)
async def test_a_write_that_a_web_page_could_send_without_preflight_is_415(
    client: httpx.AsyncClient, store: MemoryTileStore, content_type: str | None
) -> None:
    headers = {"If-None-Match": "*", **bearer("car-1", "write")}
    if content_type is not None:
        headers["Content-Type"] = content_type
    assert_refused(await client.put(URL, content=tile_bytes(1), headers=headers), 415, "unsupported_media_type")
    r = await client.post(
        batch_write_path(MAP), content=batch(), headers={k: v for k, v in headers.items() if k != "If-None-Match"}
    )
    assert_refused(r, 415, "unsupported_media_type")
    r = await client.put(map_path("other"), content=CONFIG.model_dump_json(), headers=headers)  # JSON in disguise
    assert_refused(r, 415, "unsupported_media_type")
    assert store.commits(MAP) == [] and store.map_ids() == [MAP]


async def test_cors_is_off_by_default_and_on_for_the_listed_origins(make_client: Factory) -> None:
    preflight = {"Origin": "https://ops.example", "Access-Control-Request-Method": "PUT"}
    off = make_client()
    r = await off.options(URL, headers=preflight)
    assert "access-control-allow-origin" not in r.headers
    r = await off.get(tiles_path(MAP), headers={"Origin": "https://ops.example", **bearer()})
    assert "access-control-allow-origin" not in r.headers
    on = make_client(cors_origins=["https://ops.example"])
    r = await on.options(URL, headers={**preflight, "Access-Control-Request-Headers": "authorization, if-match"})
    assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "https://ops.example"
    r = await put_tile(on, 1, {"If-None-Match": "*", "Origin": "https://ops.example", **bearer("ops", "write")})
    assert r.status_code == 201 and r.headers["access-control-allow-origin"] == "https://ops.example"
    assert_refused(await put_tile(on, 1, {"If-Match": "*", "Origin": "https://evil.example", **bearer()}), 403)


async def test_rate_limit_per_subject(make_client: Factory) -> None:
    client = make_client(rate_limit_writes_per_s=0.5, rate_limit_burst=2)
    car = bearer("car-1", "write")
    statuses = [(await put_tile(client, 0, {"If-None-Match": "*", **car})).status_code]
    for i in (1, 2):
        r = await put_tile(client, i, {"If-Match": "*", **car})
        statuses.append(r.status_code)
    assert statuses == [201, 200, 429]
    assert int(r.headers["Retry-After"]) >= 1
    assert (await put_tile(client, 9, {"If-Match": "*", **bearer("car-2", "write")})).status_code == 200  # per subject


# -- quarantine ----------------------------------------------------------------------------------


def _chain_ok(store: TileStore, key: TileKey) -> list:
    log = store.commits(MAP, tile=key, limit=1000)
    assert log[0].base_etag is None and all(b.base_etag == a.etag for a, b in zip(log, log[1:]))
    return log


@pytest.fixture(params=["memory", "zarr"])
def history_store(request: pytest.FixtureRequest, tmp_path: Path):
    store: TileStore = (
        MemoryTileStore(history_versions=3)
        if request.param == "memory"
        else ZarrTileStore(tmp_path / "store", history_versions=3)
    )
    store.create_map(MAP, CONFIG)
    yield store
    store.close()


async def test_quarantine_restores_the_latest_commits_and_reports_the_rest(
    make_client: Factory, history_store: TileStore
) -> None:
    client = make_client(tile_store=history_store)
    v_token = bearer("vehicle-07", "write")
    tiles = {name: TileKey(i, 0) for i, name in enumerate(["created", "tail", "built", "both", "deep", "clean"])}

    async def write(name: str, subject: str, value: float) -> str:
        key = tiles[name]
        current = history_store.head(MAP, key)
        cond = {"If-Match": current} if current else {"If-None-Match": "*"}
        headers = {**cond, **(v_token if subject == "vehicle-07" else bearer(subject, "write"))}
        r = await put_tile(client, value, headers, tile_path(MAP, key))
        assert r.status_code in (200, 201), r.text
        return r.headers["ETag"]

    await write("created", "vehicle-07", 1)  # V alone: back to the empty prior
    x = await write("tail", "car-x", 2)  # X, V, V: back to X's version
    await write("tail", "vehicle-07", 3)
    await write("tail", "vehicle-07", 4)
    await write("built", "car-x", 5)  # X, V, Y: Y built on V — reported, unchanged
    await write("built", "vehicle-07", 6)
    y_built = await write("built", "car-y", 7)
    await write("both", "car-x", 8)  # X, V, Y, V: back to Y's (which holds V's first), V's first reported
    await write("both", "vehicle-07", 9)
    y_both = await write("both", "car-y", 10)
    await write("both", "vehicle-07", 11)
    await write("deep", "car-x", 12)  # X then V five times: X's bytes are beyond the 3 versions kept
    for i in range(5):
        await write("deep", "vehicle-07", 13 + i)
    await write("clean", "car-x", 20)  # never touched by V
    before = {name: history_store.head(MAP, key) for name, key in tiles.items()}

    admin_json = {**bearer("alice", "admin"), "Content-Type": "application/json"}
    dry = QuarantineReport.model_validate(
        (await client.post(QUARANTINE_PATH, json={"subject": "vehicle-07", "dry_run": True}, headers=admin_json)).json()
    )
    assert dry.revoked is None and {t.action for t in dry.maps[0].tiles} == {
        "would_restore",
        "built_upon",
        "unrestorable",
    }
    assert {name: history_store.head(MAP, key) for name, key in tiles.items()} == before  # nothing changed
    assert (await client.get(tiles_path(MAP), headers=v_token)).status_code == 200  # nor revoked

    r = await client.post(QUARANTINE_PATH, json={"subject": "vehicle-07", "reason": "bad camera"}, headers=admin_json)
    assert r.status_code == 200, r.text
    report = QuarantineReport.model_validate(r.json())
    assert report.writer == "quarantine:alice" and report.revoked is not None and report.revoked.reason == "bad camera"
    (m,) = report.maps
    assert len(m.commits) == 1 + 2 + 1 + 2 + 5 and {c.writer for c in m.commits} == {"vehicle-07"}
    by = {(t.tx, t.ty): t for t in m.tiles}
    got = {name: by.get((k.tx, k.ty)) for name, k in tiles.items()}
    assert got["clean"] is None

    assert got["created"].action == "restored" and got["created"].restored_to is None
    assert (await client.get(tile_path(MAP, tiles["created"]), headers={**bearer(), **IDENTITY})).content == tile_bytes(
        0
    )

    assert got["tail"].action == "restored" and got["tail"].restored_to == x and len(got["tail"].undone) == 2
    assert history_store.get(MAP, tiles["tail"]).data == tile_bytes(2)

    assert got["built"].action == "built_upon" and got["built"].built_by == ["car-y"]
    assert history_store.head(MAP, tiles["built"]) == y_built == before["built"]

    assert got["both"].action == "restored" and got["both"].restored_to == y_both
    assert len(got["both"].built_upon) == 1 and got["both"].built_by == ["car-y"]
    assert history_store.get(MAP, tiles["both"]).data == tile_bytes(10)

    assert got["deep"].action == "unrestorable" and "no longer kept" in got["deep"].detail
    assert history_store.head(MAP, tiles["deep"]) == before["deep"]

    for name in ("created", "tail", "both"):  # new commits on top, chains intact, by the operator
        log = _chain_ok(history_store, tiles[name])
        assert log[-1].writer == "quarantine:alice" and log[-1].etag == got[name].etag
        assert log[-2].etag == before[name]
    assert history_store.head(MAP, tiles["clean"]) == before["clean"]

    # the writer is locked out; running it again changes nothing
    assert_401(await put_tile(client, 99, {"If-Match": "*", **v_token}, tile_path(MAP, tiles["clean"])))
    commits = len(history_store.commits(MAP, limit=1000))
    again = QuarantineReport.model_validate(
        (await client.post(QUARANTINE_PATH, json={"subject": "vehicle-07"}, headers=admin_json)).json()
    )
    actions = {(t.tx, t.ty): t.action for t in again.maps[0].tiles}
    assert [actions[(tiles[n].tx, tiles[n].ty)] for n in ("created", "tail", "both", "built", "deep")] == [
        "already_restored",
        "already_restored",
        "already_restored",
        "built_upon",
        "unrestorable",
    ]
    assert len(history_store.commits(MAP, limit=1000)) == commits


async def test_quarantine_of_an_unknown_map_is_404_and_revokes_nothing(client: httpx.AsyncClient) -> None:
    r = await client.post(
        QUARANTINE_PATH,
        json={"subject": "car-1", "maps": ["no-such-map"]},
        headers={**bearer(), "Content-Type": "application/json"},
    )
    assert_refused(r, 404)
    assert (await client.get(REVOCATIONS_PATH, headers=bearer())).json()["subjects"] == []


# -- the commands and a real server --------------------------------------------------------------


def nmp_server(*args: str, env: dict[str, str] | None = None, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [sys.executable, "-m", "nmp.server", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, **(env or {})},
    )
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def test_cli_help_shows_the_auth_options_and_commands() -> None:
    out = nmp_server("--help").stdout
    for option in ("--no-auth", "--auth-reads", "--auth-public-key-file", "--cors-origin", "--history-versions"):
        assert option in out
    assert "token issue" in out and "quarantine" in out
    for command in (("token", "issue"), ("token", "revoke"), ("quarantine",), ("keygen",)):
        assert nmp_server(*command, "--help").stdout.startswith("usage: nmp-server")


def test_cli_keygen_issue_and_revoke(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    nmp_server("keygen", "--out", str(keys))
    private = keys / "signing-key.pem"
    assert stat.S_IMODE(private.stat().st_mode) == 0o600
    assert nmp_server("keygen", "--out", str(keys), check=False).returncode == 2  # never silently replaced
    public = (keys / "signing-key.pub.pem").read_bytes()

    out = nmp_server(
        "token", "issue", "--subject", "vehicle-07", "--scope", "write", "--ttl", "2h", "--key", str(private), "--json"
    ).stdout
    issued = json.loads(out)
    claims = jwt.decode(issued["token"], public, algorithms=["EdDSA"], audience="nmp-tile-service")
    assert claims["sub"] == "vehicle-07" and claims["scope"] == "write" and claims["jti"] == issued["jti"]
    assert 7100 < claims["exp"] - claims["iat"] < 7300
    bad = nmp_server("token", "issue", "--subject", "quarantine:x", "--key", str(private), check=False)
    assert bad.returncode == 2 and "reserved" in bad.stderr
    # a key that the configured server would not accept is refused before it signs anything
    wrong = nmp_server(
        "token", "issue", "--subject", "a", "--store", str(tmp_path / "s"),
        env={"NMP_SERVER_AUTH_PUBLIC_KEY_FILE": str(keys / "signing-key.pub.pem")}, check=False,
    )  # fmt: skip
    assert wrong.returncode == 2 and "not among the server's public keys" in wrong.stderr

    revoked = tmp_path / "revoked.json"
    common = ("--revocations-file", str(revoked))
    nmp_server("token", "revoke", issued["token"], *common)  # a whole token: its jti and expiry
    nmp_server("token", "revoke", "ab" * 16, *common)  # a jti
    nmp_server("token", "revoke", "vehicle-08", "--reason", "stolen", *common)  # a subject
    doc = json.loads(nmp_server("token", "revoked", *common).stdout)
    assert {t["jti"] for t in doc["tokens"]} == {issued["jti"], "ab" * 16}
    assert [(s["subject"], s["reason"]) for s in doc["subjects"]] == [("vehicle-08", "stolen")]
    assert next(t for t in doc["tokens"] if t["jti"] == issued["jti"])["expires_at"] == pytest.approx(claims["exp"])


@pytest.mark.e2e
def test_cli_tokens_and_quarantine_against_a_running_server(tmp_path: Path) -> None:
    """The default deployment: no key configured, so the server makes one in its store; the CLI signs with it."""
    server = LiveServer(tmp_path / "store").start()
    try:
        store_args = ("--store", str(server.store))
        assert (server.store / "_nmp_auth" / "signing-key.pem").exists()
        assert httpx.put(server.url + map_path(MAP), json=CONFIG.model_dump()).status_code == 401

        def issue(subject: str, scope: str) -> str:
            return nmp_server("token", "issue", "--subject", subject, "--scope", scope, *store_args).stdout.strip()

        car = {"Authorization": f"Bearer {issue('vehicle-07', 'write')}"}
        other = {"Authorization": f"Bearer {issue('car-x', 'write')}"}
        with httpx.Client(base_url=server.url) as http:
            assert http.put(map_path(MAP), json=CONFIG.model_dump(), headers=car).status_code == 201
            a, b = tile_path(MAP, TileKey(0, 0)), tile_path(MAP, TileKey(1, 0))
            etag = http.put(a, content=tile_bytes(1), headers={"If-None-Match": "*", **OCTETS, **other}).headers["ETag"]
            assert http.put(a, content=tile_bytes(2), headers={"If-Match": etag, **OCTETS, **car}).status_code == 200
            assert (
                http.put(b, content=tile_bytes(3), headers={"If-None-Match": "*", **OCTETS, **car}).status_code == 201
            )

            proc = nmp_server(
                "quarantine", "--subject", "vehicle-07", "--server", server.url, "--operator", "alice", *store_args
            )
            report = QuarantineReport.model_validate_json(proc.stdout)
            assert {(t.tx, t.ty): t.action for t in report.maps[0].tiles} == {(0, 0): "restored", (1, 0): "restored"}
            assert "2 restored" in proc.stderr
            reader = {"Authorization": f"Bearer {issue('dashboard', 'read')}", **IDENTITY}
            assert http.get(a, headers=reader).content == tile_bytes(1)
            assert http.get(b, headers=reader).content == encode_tile(np.zeros(CONFIG.grid().tile_shape, "<f2"))
            log = http.get(commits_path(MAP), headers=reader).json()["commits"]
            assert [c["writer"] for c in log][-2:] == ["quarantine:alice", "quarantine:alice"]
            r = http.put(a, content=tile_bytes(9), headers={"If-Match": "*", **OCTETS, **car})
            assert r.status_code == 401  # the quarantine revoked vehicle-07

            # a revocation written by the CLI while the server runs takes effect within about a second
            nmp_server("token", "revoke", "car-x", *store_args)
            deadline = time.monotonic() + 5
            while http.get(tiles_path(MAP), headers=other).status_code == 200:
                assert time.monotonic() < deadline
                time.sleep(0.1)
            assert http.get(tiles_path(MAP), headers=other).status_code == 401
    finally:
        server.stop()
    # with the server stopped, the store is quarantined directly (here: nothing left to undo)
    proc = nmp_server("quarantine", "--subject", "vehicle-07", "--operator", "bob", "--store", str(server.store))
    report = QuarantineReport.model_validate_json(proc.stdout)
    assert {t.action for t in report.maps[0].tiles} == {"already_restored"}
