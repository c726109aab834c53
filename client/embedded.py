"""The embedded default: a real tile server on loopback over a persistent local Zarr store.

It is a separate process (``python -m nmp.server``), so the client still talks to it over HTTP
exactly as it would to the cloud service, and never imports the server.  It needs no set-up:
each :class:`EmbeddedServer` makes its own Ed25519 key pair (in memory; the server gets only
the public key) and mints the tokens its vehicles use (:meth:`EmbeddedServer.token`), so the
server runs with authentication on, as in production.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

from nmp.client.errors import ServerUnavailable
from nmp.contract.tokens import DEFAULT_AUDIENCE, generate_key_pair, mint_token


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class EmbeddedServer:
    """``with EmbeddedServer(store) as url: ...`` — starts, waits for ``/healthz``, stops on exit."""

    def __init__(self, store: Path, *, port: int | None = None, log_path: Path | None = None) -> None:
        self.store = Path(store)
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_path
        self.proc: subprocess.Popen | None = None
        # One key pair per instance, so that tokens stay valid across stop()/start() of the same server.
        self._signing_key, self._public_key = generate_key_pair()

    def token(self, subject: str = "vehicle-0", scope: str = "write", ttl_s: float = 7 * 86400) -> str:
        """A bearer token this server accepts, for ``subject`` (the writer its commit log records)."""
        return mint_token(self._signing_key, subject=subject, scopes=scope, ttl_s=ttl_s).token

    def auth_headers(self, subject: str = "vehicle-0", scope: str = "write") -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token(subject, scope)}"}

    def start(self, timeout_s: float = 60.0) -> str:
        self.store.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path or os.devnull, "ab")
        cmd = [
            sys.executable,
            "-m",
            "nmp.server",
            "--store",
            str(self.store),
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
        ]
        env = {k: v for k, v in os.environ.items() if not k.startswith("NMP_SERVER_AUTH")}
        env.update(
            NMP_SERVER_AUTH="true",
            NMP_SERVER_AUTH_PUBLIC_KEY=self._public_key.decode(),
            NMP_SERVER_AUTH_AUDIENCE=DEFAULT_AUDIENCE,
        )
        self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        log.close()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise ServerUnavailable(f"embedded server exited with code {self.proc.returncode}; see {self.log_path}")
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1.0).status_code == 200:
                    return self.url
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.stop()
        raise ServerUnavailable(f"embedded server did not become healthy within {timeout_s:.0f} s")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None

    def __enter__(self) -> str:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
