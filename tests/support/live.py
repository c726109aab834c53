"""A real ``python -m nmp.server`` subprocess on loopback, for end-to-end tests (and the client's).

    server = LiveServer(tmp_path / "store").start()   # picks a free port, waits for /healthz
    httpx.get(server.url + "/healthz")
    server.kill()        # SIGKILL: no shutdown, no flush — a crash
    server.start()       # same store, same port
    server.stop()        # SIGTERM, graceful
    server.client(subject="car-7", scope="write")   # an httpx.Client with a token of that subject

The server runs as configured by default: tokens required, with the key pair it generates in
``<store>/_nmp_auth``; :meth:`LiveServer.token` signs with that key.

The ``live_server`` pytest fixture (``tests/conftest.py``) yields one of these, started.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from nmp.contract.api import HEALTH_PATH, TILE_MEDIA_TYPE
from nmp.contract.tokens import mint_token

_LISTENING = re.compile(r"listening on http://(\S+):(\d+) ")


def _default_content_type(request: httpx.Request) -> None:
    if request.method in ("PUT", "POST") and "content-type" not in request.headers:
        request.headers["Content-Type"] = TILE_MEDIA_TYPE


class LiveServer:
    """One server process at a time over a fixed store directory; restarts keep the port."""

    def __init__(
        self,
        store: str | Path,
        *,
        backend: str = "zarr",
        host: str = "127.0.0.1",
        port: int = 0,
        log_level: str = "warning",
        extra_args: tuple[str, ...] = (),
        env: dict[str, str] | None = None,
        startup_timeout_s: float = 30.0,
    ) -> None:
        self.store = Path(store)
        self.backend = backend
        self.host = host
        self.port = port
        self.log_level = log_level
        self.extra_args = extra_args
        self.env = env
        self.startup_timeout_s = startup_timeout_s
        self.log_path = self.store.parent / f"{self.store.name}.server.log"
        self.process: subprocess.Popen | None = None
        self.starts = 0

    @property
    def url(self) -> str:
        """Base URL, e.g. ``http://127.0.0.1:43817`` (known after the first start)."""
        if not self.port:
            raise RuntimeError("the server has not been started yet")
        return f"http://{self.host}:{self.port}"

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def command(self) -> list[str]:
        return [
            sys.executable,
            "-m",
            "nmp.server",
            "--store",
            str(self.store),
            "--backend",
            self.backend,
            "--host",
            self.host,
            "--port",
            str(self.port),
            "--log-level",
            self.log_level,
            *self.extra_args,
        ]

    def start(self) -> LiveServer:
        """Start the process (first time: on a free port) and wait until ``/healthz`` answers 200."""
        if self.running:
            raise RuntimeError("already running")
        self.store.parent.mkdir(parents=True, exist_ok=True)
        offset = self.log_path.stat().st_size if self.log_path.exists() else 0
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **(self.env or {})}
        with self.log_path.open("ab") as log:
            self.process = subprocess.Popen(self.command(), stdout=log, stderr=subprocess.STDOUT, env=env)
        self.starts += 1
        deadline = time.monotonic() + self.startup_timeout_s
        self.port = self._wait_for_port(offset, deadline)
        self._wait_healthy(deadline)
        return self

    def _wait_for_port(self, offset: int, deadline: float) -> int:
        while time.monotonic() < deadline:
            with self.log_path.open("rb") as log:
                log.seek(offset)
                m = _LISTENING.search(log.read().decode(errors="replace"))
            if m:
                return int(m.group(2))
            self._check_alive()
            time.sleep(0.02)
        raise TimeoutError(f"server printed no startup line within {self.startup_timeout_s} s:\n{self.log_tail()}")

    def _wait_healthy(self, deadline: float) -> None:
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.url + HEALTH_PATH, timeout=2.0).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            self._check_alive()
            time.sleep(0.02)
        raise TimeoutError(f"/healthz did not answer 200 within {self.startup_timeout_s} s:\n{self.log_tail()}")

    def _check_alive(self) -> None:
        if self.process is not None and self.process.poll() is not None:
            raise RuntimeError(f"server exited with status {self.process.returncode}:\n{self.log_tail()}")

    def kill(self) -> None:
        """SIGKILL, like a crash or the OOM killer: nothing is flushed or closed."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait()

    def stop(self, timeout_s: float = 10.0) -> None:
        """SIGTERM and wait for a graceful exit (SIGKILL after ``timeout_s``)."""
        if self.process is None or self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()

    def restart(self, *, kill: bool = False) -> LiveServer:
        (self.kill if kill else self.stop)()
        return self.start()

    def token(self, subject: str = "test-client", scope: str = "admin", *, ttl_s: float = 3600) -> str:
        """A token signed with the key the server generated in its store (it must have started once)."""
        key = (self.store / "_nmp_auth" / "signing-key.pem").read_bytes()
        return mint_token(key, subject=subject, scopes=scope, ttl_s=ttl_s).token

    def auth_headers(self, subject: str = "test-client", scope: str = "admin") -> dict[str, str]:
        """An ``Authorization`` header; none when the server made no key (it runs with ``NMP_SERVER_AUTH=false``)."""
        if not (self.store / "_nmp_auth" / "signing-key.pem").exists():
            return {}
        return {"Authorization": f"Bearer {self.token(subject, scope)}"}

    def client(self, *, subject: str = "test-client", scope: str = "admin", **kwargs) -> httpx.Client:
        """An ``httpx.Client`` for this server that sends a token of ``subject``.

        Bare-bytes writes get ``Content-Type: application/octet-stream``, as every client of ours sends
        (the server refuses a write without one: a browser's simple request).
        """
        headers = {**self.auth_headers(subject, scope), **kwargs.pop("headers", {})}
        hooks = kwargs.pop("event_hooks", {})
        hooks.setdefault("request", []).append(_default_content_type)
        return httpx.Client(base_url=self.url, headers=headers, event_hooks=hooks, **kwargs)

    def log_tail(self, lines: int = 40) -> str:
        if not self.log_path.exists():
            return "(no log)"
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])

    def __enter__(self) -> LiveServer:
        return self.start() if not self.running else self

    def __exit__(self, *exc: object) -> None:
        self.stop()
