"""What ``/healthz`` says about the store's services, probed in the background, never on a request.

Each service the store names (:meth:`~server.storage.base.TileStore.health_checks`: the scale-out
backend's ``database`` and ``object_store``) is checked once a second in a daemon thread of its own,
one check in flight per service.  A check that has not answered within :data:`PROBE_TIMEOUT_S`
makes the service ``"timeout"`` (until a later check answers), as does one that raised
:class:`TimeoutError`; one that raised anything else makes it ``"unavailable"``.
``/healthz`` only reads these states: it answers at once however long a service hangs, and a hung
service holds one thread per service, not one per request.

Where the store's metadata may block (:attr:`~server.storage.base.TileStore.blocking_metadata`), the
map count ``/healthz`` reports is the last one a background check read, too.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from nmp.server.storage import TileStore

log = logging.getLogger(__name__)

PROBE_INTERVAL_S = 1.0  # a check starts this often per service (when the last one has ended)
PROBE_TIMEOUT_S = 0.8  # a check not answered by then: the service is "timeout"
MAPS = "maps"  # the map count's check (not a service)


@dataclass
class _Probe:
    name: str
    check: Callable[[], object]
    state: str = "ok"  # "ok" | "timeout" | "unavailable"
    value: object = None  # what the last successful check returned
    settled: float | None = None  # monotonic time of the last check that answered
    started: float | None = None  # monotonic start of the check in flight
    future: asyncio.Future | None = None


class HealthMonitor:
    """The states of ``store``'s services: :meth:`run` probes them (a task of the app's lifespan)."""

    def __init__(self, store: TileStore) -> None:
        self.store = store
        checks = dict(store.health_checks())
        if store.blocking_metadata:
            checks[MAPS] = lambda: len(store.map_ids())
        self._probes = [_Probe(name, check) for name, check in checks.items()]
        self.rounds = 0

    @property
    def active(self) -> bool:
        """Whether there is anything to probe (a store without outside services has nothing)."""
        return bool(self._probes)

    async def run(self) -> None:
        """Probe forever, once per :data:`PROBE_INTERVAL_S` (cancel to stop)."""
        while True:
            started = time.monotonic()
            await self.probe()
            await asyncio.sleep(max(0.0, PROBE_INTERVAL_S - (time.monotonic() - started)))

    async def probe(self) -> None:
        """One round: start a check of every service that has none in flight, wait up to
        :data:`PROBE_TIMEOUT_S` for the answers, mark the services still silent ``"timeout"``."""
        loop = asyncio.get_running_loop()
        for probe in self._probes:
            if probe.future is None:
                probe.started, probe.future = time.monotonic(), loop.create_future()
                threading.Thread(
                    target=_check, args=(loop, probe.check, probe.future), name=f"nmp-health-{probe.name}", daemon=True
                ).start()
        pending = [p.future for p in self._probes if p.future is not None]
        deadline = min(p.started for p in self._probes if p.started is not None) + PROBE_TIMEOUT_S
        await asyncio.wait(pending, timeout=max(0.0, deadline - time.monotonic()))
        now = time.monotonic()
        for probe in self._probes:
            future = probe.future
            if future is not None and future.done():
                probe.future, probe.started, probe.settled = None, None, now
                if (exc := future.exception()) is None:
                    probe.state, probe.value = "ok", future.result()
                else:
                    state = "timeout" if isinstance(exc, TimeoutError) else "unavailable"
                    if probe.state != state:
                        log.warning("health: %s %s: %s: %s", probe.name, state, type(exc).__name__, exc)
                    probe.state = state
            elif probe.started is not None and now - probe.started >= PROBE_TIMEOUT_S:
                if probe.state != "timeout":
                    log.warning("health: %s has not answered a check for %.1f s", probe.name, now - probe.started)
                probe.state = "timeout"
        self.rounds += 1

    def report(self) -> tuple[dict[str, str], float | None, int | None]:
        """The services' states, the age in seconds of the oldest answer behind them (None before
        the first), and the map count a background check read (None where nobody reads it)."""
        states = {p.name: p.state for p in self._probes if p.name != MAPS}
        settled = [p.settled for p in self._probes if p.name != MAPS]
        age = None if not settled or None in settled else time.monotonic() - min(settled)  # type: ignore[type-var]
        maps = next((p.value for p in self._probes if p.name == MAPS), None)
        return states, age, maps if isinstance(maps, int) else None


def _check(loop: asyncio.AbstractEventLoop, check: Callable[[], object], future: asyncio.Future) -> None:
    try:
        result: object = check()
        error: BaseException | None = None
    except BaseException as exc:  # any failure of the service is its state, not this thread's
        result, error = None, exc
    try:
        loop.call_soon_threadsafe(_settle, future, result, error)
    except RuntimeError:  # the loop closed meanwhile (the server stopped)
        pass


def _settle(future: asyncio.Future, result: object, error: BaseException | None) -> None:
    if future.done():
        return
    if error is None:
        future.set_result(result)
    else:
        future.set_exception(error)
