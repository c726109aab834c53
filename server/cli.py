"""``nmp-server`` (also ``python -m nmp.server``): parse arguments, bind the socket, run uvicorn."""

from __future__ import annotations

import argparse
import ctypes
import logging
import multiprocessing
import multiprocessing.connection
import signal
import socket
import sys

import uvicorn

from nmp.server import __version__, admin_cli
from nmp.server.admin_cli import COMMANDS, COMMANDS_EPILOG, add_auth_arguments, auth_arguments
from nmp.server.app import create_app
from nmp.server.auth import load_authenticator
from nmp.server.protocol import connection_budget, install_repeat_filter, raise_open_file_limit, uvicorn_config
from nmp.server.settings import ServerSettings
from nmp.server.storage import open_store

STARTUP_LINE = "nmp-server {version}: listening on http://{host}:{port} (backend={backend}, store={store})"

# Settings that are also options (``--max-json-body-bytes`` …), with their argument types.
_LIMIT_OPTIONS: dict[str, type] = {
    "max_body_bytes": int,
    "max_batch_body_bytes": int,
    "max_json_body_bytes": int,
    "max_batch_tiles": int,
    "max_concurrent_uploads": int,
    "upload_wait_s": float,
    "max_header_bytes": int,
    "header_timeout_s": float,
    "body_timeout_s": float,
    "keepalive_timeout_s": float,
    "max_connections": int,
    "write_timeout_s": float,
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="nmp-server",
        description="Serve a neural map prior store over HTTP (REST v1, docs/api.md). Unset options fall back "
        "to NMP_SERVER_* environment variables, then to the defaults.",
    )
    p.add_argument("--store", help="store directory (Zarr hierarchy + nmp-meta.sqlite3); default .nmp/store")
    p.add_argument(
        "--backend",
        choices=["zarr", "memory", "s3"],
        help="'memory' keeps nothing across restarts; 's3': chunks in an S3 bucket and metadata in PostgreSQL, "
        "shared by any number of replicas (docs/storage.md)",
    )
    p.add_argument("--s3-url", help="backend s3: the S3 endpoint URL (keys: NMP_SERVER_S3_ACCESS_KEY or AWS_*)")
    p.add_argument("--bucket", help="backend s3: the bucket holding the Zarr hierarchy")
    p.add_argument("--database-url", help="backend s3: PostgreSQL URL for tile versions and the commit log")
    p.add_argument("--host", help="interface to bind; default 127.0.0.1")
    p.add_argument("--port", type=int, help="TCP port; 0 picks a free one (printed at startup); default 8000")
    p.add_argument(
        "--workers",
        type=int,
        help="server processes sharing the socket and the store (zarr: writes decided in SQLite; s3: each is "
        "a replica); default 1",
    )
    limits = p.add_argument_group("limits", "bounds on what one client can make the server hold (docs/api.md#limits)")
    for name, kind in _LIMIT_OPTIONS.items():
        field = ServerSettings.model_fields[name]
        shown = "" if field.default is None else f"; default {field.default}"
        limits.add_argument("--" + name.replace("_", "-"), type=kind, help=f"{field.description}{shown}")
    add_auth_arguments(p)
    p.add_argument(
        "--viewer-export", metavar="DIR", help="an `nmp-client export-map` folder the web map (/viewer/) shows"
    )
    p.epilog = COMMANDS_EPILOG + " | nmp-server migrate --from DIR --to s3://BUCKET (docs/storage.md)"
    p.add_argument("--log-level", choices=["critical", "error", "warning", "info", "debug"])
    p.add_argument("--access-log", action="store_true", default=None, help="log every request")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    return p


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening socket; binding here (not in uvicorn) lets ``--port 0`` report the port it got."""
    family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    sock = socket.socket(family, kind, proto)
    # Restarting on the port of a just-killed server must not wait out TIME_WAIT.
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(address)
    sock.listen(2048)  # connections made before the app is ready wait in the backlog
    return sock


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in COMMANDS:  # keygen, token, quarantine; anything else serves
        return admin_cli.main(argv)
    if argv and argv[0] == "migrate":  # a word, not an option: serving takes no positional arguments
        from nmp.server import migrate

        return migrate.main(argv[1:])
    args = build_parser().parse_args(argv)
    given = {
        "store": args.store,
        "backend": args.backend,
        "s3_url": args.s3_url,
        "s3_bucket": args.bucket,
        "database_url": args.database_url,
        "host": args.host,
        "port": args.port,
        "workers": args.workers,
        **{name: getattr(args, name) for name in _LIMIT_OPTIONS},
        **auth_arguments(args),
        "log_level": args.log_level,
        "access_log": args.access_log,
        "viewer_export": args.viewer_export,
    }
    settings = ServerSettings(**{k: v for k, v in given.items() if v is not None})
    if missing := settings.missing_for_backend():
        print(f"nmp-server: backend {settings.backend} needs {', '.join(missing)}", file=sys.stderr)
        return 2
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        sock = bind_socket(settings.host, settings.port)
    except OSError as exc:
        print(f"nmp-server: cannot listen on {settings.host}:{settings.port}: {exc.strerror}", file=sys.stderr)
        return 2
    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    # Connections past the open-file limit would make every accept fail (and log a traceback).
    max_connections = connection_budget(settings.max_connections, raise_open_file_limit(), settings.worker_threads)
    if max_connections < settings.max_connections:
        logging.getLogger("nmp.server").warning(
            "max_connections lowered from %d to %d by the open-file limit", settings.max_connections, max_connections
        )
    store = {"memory": "memory", "s3": f"{settings.s3_url}/{settings.s3_bucket}"}.get(
        settings.backend, settings.store.resolve()
    )
    line = STARTUP_LINE.format(version=__version__, host=shown, port=port, backend=settings.backend, store=store)
    if settings.workers > 1:
        return _serve_workers(settings, sock, max_connections, line)
    server = uvicorn.Server(uvicorn_config(create_app(settings), settings, max_connections=max_connections))
    install_repeat_filter()  # after uvicorn.Config, which installs uvicorn's log handlers
    print(line, flush=True)
    server.run(sockets=[sock])
    return 0 if server.started else 1


def _serve_workers(settings: ServerSettings, sock: socket.socket, max_connections: int, line: str) -> int:
    """``--workers N``: this process holds the store (its lock, its recovery) and N children serve it.

    The children share the listening socket (the kernel hands each connection to one of them) and
    the store; every write is decided inside a SQLite write transaction, which all of them see.  With
    the s3 backend there is no lock to hold: the parent sweeps the bucket once, and each child is
    just another replica, deciding writes in PostgreSQL.
    """
    if settings.backend == "memory":
        print("nmp-server: --workers needs the zarr backend (each process would have its own memory)", file=sys.stderr)
        return 2
    log = logging.getLogger("nmp.server")
    with open_store(settings) as store:  # the lock is held, and the store recovered, before any worker starts
        load_authenticator(settings)  # a key pair is generated once, here, not raced by the workers
        log.info(
            "store open: %s at %s (%s); starting %d workers",
            store.name,
            getattr(store, "bucket", settings.store),
            store.recovery,
            settings.workers,
        )
        spawn = multiprocessing.get_context("spawn")
        workers = [
            spawn.Process(target=_worker, args=(settings.model_dump(mode="json"), sock, max_connections), daemon=True)
            for _ in range(settings.workers)
        ]
        for w in workers:
            w.start()
        print(line, flush=True)

        def stop(signum: int, _frame: object) -> None:
            for w in workers:
                if w.is_alive():
                    w.terminate()  # SIGTERM: uvicorn's graceful shutdown in each worker

        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)
        sentinels = {w.sentinel: w for w in workers}
        multiprocessing.connection.wait(list(sentinels))  # the first worker to exit ends the server
        stop(signal.SIGTERM, None)
        for w in workers:
            w.join(10)
            if w.is_alive():
                w.kill()
    failed = [w.exitcode for w in workers if w.exitcode not in (0, -signal.SIGTERM)]
    return 1 if failed else 0


def _worker(settings_json: dict, sock: socket.socket, max_connections: int) -> None:
    """One worker process: the app over the shared store and socket; dies with its parent."""
    ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: a killed server takes its workers along
    settings = ServerSettings.model_validate(settings_json)
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    with open_store(settings, worker=True) as store:
        server = uvicorn.Server(
            uvicorn_config(create_app(settings, store=store), settings, max_connections=max_connections)
        )
        install_repeat_filter()
        server.run(sockets=[sock])
