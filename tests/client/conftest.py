"""Client fixtures: a tiny frozen model, random camera frames, and the real tile service in-process.

The service is the server's own app over its in-memory store behind ``httpx.ASGITransport``
(no sockets); :class:`Outage` in front of it lets a test take the service down and back up.
"""

from __future__ import annotations

import httpx
import numpy as np
import pytest
import torch

from nmp.client.inference import CameraBatch, FrozenModel
from nmp.client.tiles import TileClient
from nmp.contract.geometry import BevSpec, GridSpec
from nmp.model import NMPConfig, NMPModel
from nmp.model.testing import random_frame

TINY_BEV = BevSpec((6.0, 9.0), (-1.5, 1.5), 0.3)  # 10 × 10 cells ahead of the car (in view): one C2P window
TINY_GRID = GridSpec(0.3, 64, 8)  # 19.2 m tiles


class Outage(httpx.AsyncBaseTransport):
    """Passes requests to ``inner`` unless ``down``; ``lose_responses`` drops replies after the server acted."""

    def __init__(self, inner: httpx.AsyncBaseTransport) -> None:
        self.inner = inner
        self.down = False
        self.lose_responses = 0
        self.requests: list[httpx.Request] = []

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        if self.down:
            raise httpx.ConnectError("tile service down (test)", request=request)
        self.requests.append(request)
        response = await self.inner.handle_async_request(request)
        if self.lose_responses:
            self.lose_responses -= 1
            await response.aread()
            raise httpx.ReadTimeout("response lost (test)", request=request)
        return response


@pytest.fixture(scope="session")
def tiny_model() -> FrozenModel:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        config = NMPConfig(
            channels=TINY_GRID.channels,
            bev=TINY_BEV,
            c2p_dim=16,
            c2p_heads=4,
            decoder_channels=8,
            encoder_kwargs={"image_channels": 8, "backbone_widths": [8, 8, 8]},
        )
        return FrozenModel(NMPModel(config), trained=False, description="test: untrained tiny model")


@pytest.fixture(scope="session")
def cameras() -> CameraBatch:
    images, intrinsics, sensor2ego = random_frame(
        image_hw=(32, 88), original_size=(352, 128), generator=torch.Generator().manual_seed(1)
    )
    return CameraBatch(images, intrinsics, sensor2ego, torch.tensor([[[352.0, 128.0]] * 6]), raw={})


@pytest.fixture
async def service(tmp_path):
    """A factory of fresh in-process tile services: ``outage, http = await service()``.

    Tokens are required, as in production: :func:`tile_client` gives each writer its own.
    """
    from contextlib import AsyncExitStack

    from nmp.server.app import create_app
    from nmp.server.settings import ServerSettings
    from nmp.server.storage import MemoryTileStore
    from tests.support.auth import auth_settings

    async with AsyncExitStack() as stack:

        async def make() -> tuple[Outage, httpx.AsyncClient]:
            settings = ServerSettings(backend="memory", **auth_settings(tmp_path / "revoked.json"))
            app = create_app(settings, store=MemoryTileStore())
            await stack.enter_async_context(app.router.lifespan_context(app))
            outage = Outage(httpx.ASGITransport(app=app))
            http = await stack.enter_async_context(httpx.AsyncClient(transport=outage, base_url="http://tiles.test"))
            return outage, http

        yield make


def tile_client(http: httpx.AsyncClient, writer: str, map_id: str = "test-map") -> TileClient:
    from tests.support.auth import token

    return TileClient(http, map_id, TINY_GRID, writer=writer, token=token(writer, "write"))


# What the fixed decoder "sees" in every frame, in the ego frame (metres).
DIVIDER_Y, BOUNDARY_Y = 2.0, -6.0
CROSSING = (5.0, -2.0, 9.0, 2.0)  # x0, y0, x1, y1


class FixedMap(FrozenModel):
    """A small real model whose decoder always outputs the same ego-frame map: where each element must land is known."""

    def step(self, current: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        updated, _ = super().step(current, prior)  # the real fusion; only the decoded map is fixed
        return updated, self.fixed_map()

    def fixed_map(self) -> np.ndarray:
        bev = self.net.config.gt_bev
        centres = bev.cell_centres()  # (H, W, 2) ego x, y
        x, y = centres[..., 0], centres[..., 1]
        probs = np.zeros((3, *bev.shape), dtype=np.float32)
        probs[0][(np.abs(y - DIVIDER_Y) < 0.35) & (np.abs(x) < 20)] = 0.9
        x0, y0, x1, y1 = CROSSING
        probs[1][(x > x0) & (x < x1) & (y > y0) & (y < y1)] = 0.8
        probs[2][np.abs(y - BOUNDARY_Y) < 0.35] = 0.7
        return probs


def shipped_shape(channels: int, backbone_widths: list[int]) -> NMPModel:
    """An untrained model with the shipped model's grid and fusion shape (60 × 30 m at 0.6 m decoded to 0.15 m,
    5-cell C2P windows, separable GRU), ``channels`` wide: what a rebase re-runs costs what it costs in a car."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        config = NMPConfig(
            channels=channels,
            bev=BevSpec(resolution_m=0.6),
            gt_scale=4,
            c2p_dim=channels,
            c2p_heads=1,
            c2p_window=5,
            gru_separable=True,
            decoder_channels=8,
            encoder_kwargs={"image_channels": channels, "backbone_widths": backbone_widths},
        )
        return NMPModel(config)


@pytest.fixture(scope="module")
def fixed_map_model() -> FixedMap:
    return FixedMap(shipped_shape(8, [8, 8, 8]), trained=False, description="test: fixed decoder output")
