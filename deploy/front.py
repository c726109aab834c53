"""The single-machine deployment in one command: nmp-server behind its nginx front (`make serve`).

    python deploy/front.py [--store .nmp/store] [--host 127.0.0.1] [--port 8080] [--workers 2]

Starts ``nmp-server --workers N`` on a loopback port with ``NMP_SERVER_FRONT=true`` (a GET of a tile
answers 307 to its immutable version URL) and nginx on ``--host:--port`` with deploy/nginx-front.conf:
nginx sends version objects from the store's disk itself (sendfile), asks the app once per token
whether it may read (cached ``--authz-cache-s``), receives each tile PUT's body into a file the app
reads (after asking whether the token may write; at most ``--put-bodies-per-token`` at once), and
passes everything else to the app.  Every other
``NMP_SERVER_*`` setting applies to the app as usual (auth, limits, history).  Ctrl-C (or SIGTERM)
stops both.  Needs nginx (Debian: ``apt-get install -y nginx``; /usr/sbin/nginx is found).
"""

from __future__ import annotations

import argparse
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CONF = Path(__file__).resolve().parent / "nginx-front.conf"


def nginx_binary() -> str:
    found = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
    if found is None:
        raise SystemExit("nginx is needed for the front: apt-get install -y nginx")
    return found


def server_command() -> list[str]:
    return [sys.executable, "-m", "nmp.server"]


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def render(
    store: Path,
    run: Path,
    *,
    host: str,
    port: int,
    app_host: str,
    app_port: int,
    workers: int,
    authz_cache_s: float = 5.0,
    front_secret: str,
    put_bodies_per_token: int = 16,
) -> Path:
    """deploy/nginx-front.conf with its placeholders filled in, written to ``run/nginx.conf``."""
    for sub in ("body", "proxy", "fastcgi", "uwsgi", "scgi", "authz"):
        (run / sub).mkdir(parents=True, exist_ok=True)
    text = CONF.read_text().format(
        user="user root;" if os.geteuid() == 0 else "",  # nginx's workers read the store as we do
        workers=workers,
        run=run,
        store=store.resolve(),
        host=host,
        port=port,
        app_host=app_host,
        app_port=app_port,
        authz_cache_s=f"{authz_cache_s:g}",
        front_secret=front_secret,
        put_bodies_per_token=put_bodies_per_token,
    )
    path = run / "nginx.conf"
    path.write_text(text)
    return path


def _wait(url: str, deadline: float, alive: list[subprocess.Popen]) -> None:
    import httpx

    while time.monotonic() < deadline:
        for p in alive:
            if p.poll() is not None:
                raise RuntimeError(f"{p.args[0]} exited with {p.returncode}")
        try:
            if httpx.get(url, timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.05)
    raise TimeoutError(f"{url} did not answer 200")


class Front:
    """The app and its front, started together (a context manager; the benchmark and the tests use it)."""

    def __init__(
        self,
        store: Path,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        workers: int = 2,
        nginx_workers: int | None = None,
        env: dict[str, str] | None = None,
        authz_cache_s: float = 5.0,
        put_bodies_per_token: int = 16,
        log_level: str = "warning",
    ) -> None:
        self.store = Path(store)
        self.host, self.port = host, port or free_port(host)
        self.app_port = free_port()
        self.workers = workers
        self.nginx_workers = nginx_workers or workers
        self.env = env or {}
        self.authz_cache_s = authz_cache_s
        self.put_bodies_per_token = put_bodies_per_token
        self.log_level = log_level
        self.run = Path(tempfile.mkdtemp(prefix="nmp-front-"))
        self.secret = secrets.token_urlsafe(32)  # lets the app trust the body files nginx names
        self.app: subprocess.Popen | None = None
        self.nginx: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def app_url(self) -> str:
        return f"http://127.0.0.1:{self.app_port}"

    def __enter__(self) -> Front:
        self.store.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, **self.env, "NMP_SERVER_FRONT": "true", "PYTHONUNBUFFERED": "1"}
        env |= {"NMP_SERVER_FRONT_SECRET": self.secret, "NMP_SERVER_FRONT_BODY_DIR": str(self.run / "body")}
        args = ["--store", str(self.store), "--host", "127.0.0.1", "--port", str(self.app_port)]
        args += ["--workers", str(self.workers), "--log-level", self.log_level]
        log = (self.run / "app.log").open("ab")
        self.app = subprocess.Popen([*server_command(), *args], env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            _wait(self.app_url + "/healthz", time.monotonic() + 60, [self.app])
            conf = render(
                self.store,
                self.run,
                host=self.host,
                port=self.port,
                app_host="127.0.0.1",
                app_port=self.app_port,
                workers=self.nginx_workers,
                authz_cache_s=self.authz_cache_s,
                front_secret=self.secret,
                put_bodies_per_token=self.put_bodies_per_token,
            )
            self.nginx = subprocess.Popen([nginx_binary(), "-c", str(conf), "-g", "daemon off;"])
            _wait(self.url + "/healthz", time.monotonic() + 20, [self.app, self.nginx])
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        for p in (self.nginx, self.app):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM if p is self.app else signal.SIGQUIT)
        for p in (self.nginx, self.app):
            if p is not None:
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        shutil.rmtree(self.run, ignore_errors=True)

    def app_log(self) -> str:
        path = self.run / "app.log"
        return path.read_text(errors="replace") if path.exists() else ""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--store", type=Path, default=Path(os.environ.get("NMP_SERVER_STORE", ".nmp/store")))
    p.add_argument("--host", default="127.0.0.1", help="where the front listens (clients connect here)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--workers", type=int, default=2, help="app worker processes and nginx worker_processes")
    p.add_argument("--authz-cache-s", type=float, default=5.0, help="how long nginx reuses a token's read decision")
    p.add_argument(
        "--put-bodies-per-token",
        type=int,
        default=16,
        help="tile PUT bodies one token may have on nginx's disk at once",
    )
    args = p.parse_args()
    stop = False

    def on_signal(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    with Front(
        args.store,
        host=args.host,
        port=args.port,
        workers=args.workers,
        authz_cache_s=args.authz_cache_s,
        put_bodies_per_token=args.put_bodies_per_token,
    ) as front:
        print(f"nmp front on {front.url} (app {front.app_url}, store {args.store.resolve()}); Ctrl-C stops", flush=True)
        while not stop and front.app.poll() is None and front.nginx.poll() is None:  # type: ignore[union-attr]
            time.sleep(0.5)


if __name__ == "__main__":
    main()
