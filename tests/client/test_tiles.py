"""The HTTP tile client over httpx.MockTransport: request shapes and error mapping, no sockets."""

import json

import httpx
import numpy as np
import pytest

from nmp.client.errors import MapConfigMismatch, RequestRejected, ServerUnavailable
from nmp.client.tiles import TileClient, TileWrite
from nmp.contract import api, wire
from nmp.contract.geometry import GridSpec, TileKey

GRID = GridSpec(0.3, 8, 2)


def client_for(handler) -> TileClient:
    http = httpx.AsyncClient(transport=httpx.MockTransport(handler), base_url="http://tiles.test")
    return TileClient(http, "berlin-se", GRID, writer="car-7")


async def test_batch_read_is_one_round_trip_and_decodes_each_status():
    tile = np.full(GRID.tile_shape, 0.5, np.float16)
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        body = api.BatchReadRequest.model_validate_json(request.content)
        assert [(t.tx, t.ty, t.if_none_match) for t in body.tiles] == [(0, 0, None), (-1, 2, '"e1"'), (5, 5, None)]
        items = [
            api.BatchReadItem(tx=0, ty=0, status=200, etag='"e0"').model_dump(),
            api.BatchReadItem(tx=-1, ty=2, status=304, etag='"e1"').model_dump(),
            api.BatchReadItem(tx=5, ty=5, status=404).model_dump(),
        ]
        return httpx.Response(200, content=wire.encode_batch(items, [wire.encode_tile(tile), b"", b""]))

    client = client_for(handler)
    got = await client.read([TileKey(0, 0), TileKey(-1, 2), TileKey(5, 5)], known={TileKey(-1, 2): '"e1"'})
    assert len(seen) == 1 and seen[0].url.path == "/v1/maps/berlin-se/tiles:read"
    assert seen[0].headers[api.WRITER_HEADER] == "car-7"
    assert got[TileKey(0, 0)].etag == '"e0"' and (got[TileKey(0, 0)].tile == tile).all()
    assert got[TileKey(-1, 2)].not_modified
    assert got[TileKey(5, 5)].etag is None and got[TileKey(5, 5)].tile is None


async def test_batch_write_sends_conditions_and_counts_conflicts():
    def handler(request: httpx.Request) -> httpx.Response:
        assert request.headers["content-type"] == api.BATCH_MEDIA_TYPE
        items, payloads = wire.decode_batch(request.content)
        assert items[0]["if_match"] == '"base"' and items[0]["if_none_match"] is None
        assert items[1]["if_match"] is None and items[1]["if_none_match"] == "*"
        assert all(len(p) == GRID.tile_nbytes for p in payloads)
        results = [
            api.BatchWriteResult(tx=1, ty=1, status=200, etag='"new"'),
            api.BatchWriteResult(tx=2, ty=2, status=412, etag='"theirs"'),
        ]
        return httpx.Response(200, json=json.loads(api.BatchWriteResponse(tiles=results).model_dump_json()))

    client = client_for(handler)
    t = GRID.empty_tile()
    res = await client.write([TileWrite(TileKey(1, 1), t, '"base"'), TileWrite(TileKey(2, 2), t, None)])
    assert res[TileKey(1, 1)].status == 200 and res[TileKey(2, 2)].etag == '"theirs"'
    assert client.traffic.conflicts == 1 and client.traffic.acked_etags == ['"new"']
    assert client.traffic.bytes_up > 2 * GRID.tile_nbytes


@pytest.mark.parametrize(
    "handler",
    [
        lambda r: (_ for _ in ()).throw(httpx.ConnectError("refused", request=r)),
        lambda r: httpx.Response(503, json={"error": "unavailable", "detail": "draining"}),
    ],
    ids=["connection-refused", "http-503"],
)
async def test_outages_become_server_unavailable(handler):
    with pytest.raises(ServerUnavailable):
        await client_for(handler).read([TileKey(0, 0)])


async def test_4xx_is_rejected_with_the_servers_detail():
    client = client_for(lambda r: httpx.Response(404, json={"error": "map_not_found", "detail": "no map 'berlin-se'"}))
    with pytest.raises(RequestRejected, match="no map 'berlin-se'"):
        await client.read([TileKey(0, 0)])


async def test_map_with_another_grid_is_a_config_mismatch():
    client = client_for(lambda r: httpx.Response(409, json={"error": "map_config_conflict", "detail": "channels 64"}))
    with pytest.raises(MapConfigMismatch):
        await client.ensure_map()


async def test_ensure_map_names_the_model_whose_features_the_layer_holds():
    sent = []

    def handler(request: httpx.Request) -> httpx.Response:
        if request.method == "PUT":
            sent.append(json.loads(request.content))
            return httpx.Response(201, json={})
        config = {**sent[-1]}
        return httpx.Response(200, json={"map_id": "berlin-se", "config": config, "tiles": 0, "bytes": 0, "commits": 0})

    http = httpx.AsyncClient(transport=httpx.MockTransport(handler), base_url="http://nmp")
    info = await TileClient(http, "berlin-se", GRID, model_id="nmp-0123456789abcdef").ensure_map()
    assert sent[0]["model"] == "nmp-0123456789abcdef" and info.config.model == "nmp-0123456789abcdef"


async def test_every_request_carries_the_bearer_token():
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request.headers.get("authorization"))
        return httpx.Response(200, json={"map_id": "berlin-se", "tiles": []})

    http = httpx.AsyncClient(transport=httpx.MockTransport(handler), base_url="http://tiles.test")
    await TileClient(http, "berlin-se", GRID, token="abc.def.ghi").listing()
    await TileClient(http, "berlin-se", GRID).listing()  # no token: none sent
    assert seen == ["Bearer abc.def.ghi", None]


async def test_a_rate_limited_request_is_retried_later_not_rejected():
    client = client_for(lambda r: httpx.Response(429, json={"error": "rate_limited", "detail": "slow down"}))
    with pytest.raises(ServerUnavailable, match="429"):
        await client.read([TileKey(0, 0)])
    assert client.outages == 1
