"""The app under the production uvicorn configuration, in a thread of the test process, on loopback.

For connection-level tests (slowloris, connection caps, keep-alive after errors) that need real
sockets but also the test's monkeypatches and log capture, which a subprocess would not share::

    with ThreadedServer(create_app(settings, store=store), settings) as server:
        socket.create_connection(("127.0.0.1", server.port))
"""

from __future__ import annotations

import threading
import time
from typing import Any

import uvicorn

from nmp.server.cli import bind_socket
from nmp.server.protocol import uvicorn_config
from nmp.server.settings import ServerSettings


class ThreadedServer:
    """uvicorn with :func:`server.protocol.uvicorn_config` in a daemon thread; ``port`` once started."""

    def __init__(self, app: Any, settings: ServerSettings, *, max_connections: int | None = None) -> None:
        self.config = uvicorn_config(app, settings, max_connections=max_connections)
        self.server = uvicorn.Server(self.config)
        self.sock = bind_socket("127.0.0.1", 0)
        self.port: int = self.sock.getsockname()[1]
        self._thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def protocol(self) -> Any:
        """The protocol class of this server (its ``idle``, ``evicted`` and ``shed`` counters)."""
        return self.config.http

    def __enter__(self) -> ThreadedServer:
        self._thread.start()
        deadline = time.monotonic() + 10
        while not self.server.started:
            if time.monotonic() > deadline or not self._thread.is_alive():
                raise RuntimeError("the in-process server did not start")
            time.sleep(0.01)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self._thread.join(10)
        self.sock.close()
