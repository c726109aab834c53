"""``nmp-client``: replay recorded drives through the vehicle runtime, one car or a fleet.

Without ``--server`` an embedded tile server is started on 127.0.0.1 over a persistent local
Zarr store (``--store``, default ``.nmp/store``), so a second run reads the prior the first wrote;
it mints its own tokens.  ``replay`` keeps the vehicle's tile cache next to that store
(``--cache-dir``, default ``.nmp/cache``), so the second run revalidates its tiles (304s)
instead of downloading them again.  An external server takes ``--token`` (or
``NMP_CLIENT_TOKEN``), or ``--signing-key`` to mint one token per vehicle (a test harness
holding the operator's key).

Pending uploads survive the process: with a cache folder (the default) every observation is
written to its upload spool before it is uploaded, and one not committed when the process ends
(the service unreachable, the process killed) is sent by the next run on the same cache folder.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

from nmp.client.embedded import EmbeddedServer
from nmp.client.errors import ClientError, PathError, ReplayError
from nmp.client.fleet import run_fleet
from nmp.client.inference import load_frozen_model
from nmp.client.replay import ReplayOptions, public_summary, replay_scene
from nmp.client.spool import SpoolError
from nmp.client.uploader import FULL_TILES, UploadPolicy
from nmp.contract.scene import SceneError, load_scene
from nmp.contract.tokens import TokenFormatError, mint_token

DEFAULT_STORE = Path(".nmp/store")
DEFAULT_CACHE = Path(".nmp/cache")  # the cache (and upload spool) of `replay --server` without --cache-dir

# Exit codes (docs/client.md "Exit codes"; also in `nmp-client replay --help`).
EXIT_OK = 0  # every update committed (fleet: and the audit found nothing)
EXIT_AUDIT = 1  # fleet: the commit-log audit found a fault
EXIT_USAGE = 2  # a bad scene, path, option or token: nothing was driven
EXIT_SERVICE = 3  # the tile service refused the drive (another model's map layer, a rejected request)
EXIT_SPOOLED = 4  # updates not yet committed: kept in the upload spool, sent by the next run
EXIT_LOST = 5  # updates that could not be kept: no spool (--no-cache-dir), or the spool was full
EXIT_CODES = f"""exit codes:
  {EXIT_OK}  every update committed
  {EXIT_AUDIT}  (fleet) the commit-log audit found lost or duplicated updates
  {EXIT_USAGE}  bad input: scene, path (--store, --cache-dir, --out), option or token; nothing driven
  {EXIT_SERVICE}  the tile service refused the drive (e.g. a map layer of another model)
  {EXIT_SPOOLED}  updates not yet committed (service unreachable or went away): they are in the upload
     spool under the cache folder, and the next run with the same cache folder sends them
  {EXIT_LOST}  updates not kept: pending at exit without a spool (--no-cache-dir), or frames the full
     spool refused
"""
# ``--uplink``: the upload policies a user picks from (client/uploader.py).
UPLINKS = {"delta8": UploadPolicy(), "delta16": UploadPolicy(quantise=False), "full": FULL_TILES}


TokenFor = Callable[[str], str] | None  # writer → its bearer token


@contextmanager
def _server(args, out: Path) -> Iterator[tuple[str, TokenFor]]:
    """The base URL and where each writer's token comes from: an external server, or an embedded one."""
    if args.server:
        yield args.server.rstrip("/"), _external_tokens(args)
        return
    server = EmbeddedServer(args.store, log_path=out / "server.log")
    print(f"embedded tile server on {server.url} over store {args.store} (log: {out / 'server.log'})", file=sys.stderr)
    with server as base_url:
        yield base_url, server.token


def _external_tokens(args) -> TokenFor:
    token = args.token or os.environ.get("NMP_CLIENT_TOKEN")
    if args.signing_key is not None:
        pem = args.signing_key.read_bytes()
        return lambda writer: mint_token(pem, subject=writer, scopes="write", ttl_s=86400).token
    if token:
        return lambda writer: token  # every writer shares its subject
    return None


def _model(args):
    model = load_frozen_model(args.checkpoint)
    if not model.trained:
        print(
            "WARNING: the model weights are UNTRAINED (fresh initialisation): the pipeline runs end to end,"
            " but predictions and mIoU are not meaningful.",
            file=sys.stderr,
        )
    return model


def usable_folders(folders: list[tuple[Path, str]]) -> None:
    """Each ``(path, option)`` as a folder this process can write in, created if missing.

    :class:`PathError` (one line) for the first that is not; nothing is created unless none of
    them is a file.
    """
    for path, option in folders:
        if path.exists() and not path.is_dir():
            raise PathError(f"{option} {path}: not a folder")
    for path, option in folders:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise PathError(f"{option} {path}: cannot create it: {exc.strerror or exc}") from None
        if not os.access(path, os.W_OK | os.X_OK):
            raise PathError(f"{option} {path}: not writable")


def _check_folders(args, out: Path, cache_dir: Path | None) -> None:
    """Every folder the command writes in, before anything starts: a bad one is one line, exit 2."""
    if args.checkpoint is not None and not args.checkpoint.is_file():
        raise PathError(f"--checkpoint {args.checkpoint}: no such file")
    folders = [] if args.server else [(args.store, "--store")]
    folders.append((out, "--out"))
    if cache_dir is not None:
        folders.append((cache_dir, "--cache-dir"))
    usable_folders(folders)


def cmd_replay(args) -> int:
    loaded = load_scene(args.scene)
    out = args.out or Path("out") / loaded.scene.scene_id
    cache_dir = _replay_cache_dir(args)
    _check_folders(args, out, cache_dir)
    model = _model(args)

    async def go(url: str, token: str | None) -> dict:
        async with httpx.AsyncClient(base_url=url, timeout=60.0) as http:
            options = ReplayOptions(
                out_dir=out,
                writer=args.writer,
                token=token,
                pictures=not args.no_pictures,
                cache_dir=cache_dir,
                uploader={"policy": UPLINKS[args.uplink]},
                vectors=args.vectors,
            )
            return await replay_scene(loaded, model, http, options)

    with _server(args, out) as (url, token_for):
        summary = asyncio.run(go(url, None if token_for is None else token_for(args.writer)))
    _report(public_summary(summary), out / "summary.json")
    return replay_exit(summary, url)


def replay_exit(summary: dict, url: str) -> int:
    """The exit code of a replay, with its one-line reason on stderr when it is not 0."""
    spool = summary.get("spool")
    if spool is not None and spool["refused"]:
        print(
            f"error: {spool['refused']} frames were not recorded: the upload spool {spool['folder']} was full"
            f" (exit {EXIT_LOST})",
            file=sys.stderr,
        )
        return EXIT_LOST
    if summary["all_uploads_committed"]:
        return EXIT_OK
    if spool is not None and spool["pending_observations"]:
        print(
            f"error: {spool['pending_observations']} observations ({spool['pending_tile_updates']} tile updates) not"
            f" committed to {url}: spooled in {spool['folder']}; the next nmp-client run with this cache folder"
            f" sends them (exit {EXIT_SPOOLED})",
            file=sys.stderr,
        )
        return EXIT_SPOOLED
    print(
        f"error: {summary['pending_tiles_at_exit']} tile updates not committed to {url} and not kept: no upload"
        f" spool without a cache folder (exit {EXIT_LOST})",
        file=sys.stderr,
    )
    return EXIT_LOST


def _replay_cache_dir(args) -> Path | None:
    """``--cache-dir``; by default ``cache`` next to the embedded server's (persistent) store, or ``.nmp/cache``."""
    if args.no_cache_dir:
        return None
    if args.cache_dir is not None:
        return args.cache_dir
    return DEFAULT_CACHE if args.server else args.store.parent / "cache"


def cmd_fleet(args) -> int:
    scenes = [load_scene(p) for p in args.scenes]
    out = args.out or Path("out") / "fleet"
    _check_folders(args, out, args.cache_dir)
    model = _model(args)
    with _server(args, out) as (url, token_for):
        summary = asyncio.run(
            run_fleet(
                scenes,
                args.vehicles,
                model,
                url,
                out_dir=out,
                pictures=args.pictures,
                progress=True,
                token_for=token_for,
                cache_dir=args.cache_dir,
                uploader_options={"policy": UPLINKS[args.uplink]},
            )
        )
    brief = {k: v for k, v in summary.items() if k != "per_vehicle"}
    _report(brief, out / "fleet_summary.json")
    if not summary["audit_ok"]:
        return EXIT_AUDIT
    codes = [replay_exit(v, url) for v in summary["per_vehicle"]]
    return max(codes)


def cmd_export_map(args) -> int:
    from tqdm import tqdm

    from nmp.client.export import ExportOptions, export_map
    from nmp.client.tiles import TileClient
    from nmp.maps.world import World

    if args.server is None and not (args.store / "zarr.json").is_file():
        raise PathError(f"--store {args.store}: not a tile store (no zarr.json); run a replay first, or pass --server")
    usable_folders([(args.out, "--out")])
    georef = None
    if args.world is not None:
        if not args.world.is_file():
            raise PathError(f"--world {args.world}: no such file")
        georef = World.load(args.world).georef
    model = _model(args)
    options = ExportOptions(
        out=args.out, halo_cells=args.halo, png_levels=args.levels, georef=georef, orientations=args.orientations
    )

    async def go(url: str, token: str | None) -> tuple:
        async with httpx.AsyncClient(base_url=url, timeout=120.0) as http:
            map_id = args.map or await _only_map(http, token)
            client = TileClient(http, map_id, model.grid(), writer="map-export", model_id=model.model_id, token=token)
            with tqdm(desc=f"decoding {map_id}", unit="tile", disable=args.quiet) as bar:
                return await export_map(client, model, options, progress=bar.update)

    if args.server:
        report = asyncio.run(
            go(args.server.rstrip("/"), _external_tokens(args) and _external_tokens(args)("map-export"))
        )
    else:
        server = EmbeddedServer(args.store, log_path=args.out / "server.log")
        with server as url:
            report = asyncio.run(go(url, server.token("map-export", scope="read")))
    print(report.line())
    print(f"elements: {report.elements}; wrote {', '.join(report.written)} in {args.out}", file=sys.stderr)
    return EXIT_OK


async def _only_map(http: httpx.AsyncClient, token: str | None) -> str:
    """The one map layer of the service (``--map`` is needed when there are several)."""
    from nmp.contract import api

    resp = await http.get(
        f"{api.API_PREFIX}/maps", headers={} if token is None else {"Authorization": f"Bearer {token}"}
    )
    if resp.status_code != 200:
        raise ClientError(f"GET {api.API_PREFIX}/maps: HTTP {resp.status_code}")
    maps = [m.map_id for m in api.MapList.model_validate_json(resp.content).maps]
    if len(maps) != 1:
        raise ReplayError(f"the service holds {len(maps)} maps ({', '.join(maps) or 'none'}): pick one with --map")
    return maps[0]


def _report(summary: dict, path: Path) -> None:
    print(json.dumps(summary, indent=2))
    print(f"wrote {path}", file=sys.stderr)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="nmp-client", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log uploader and cache events")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--server", help="tile service base URL (default: start an embedded one on loopback)")
        sp.add_argument(
            "--store", type=Path, default=DEFAULT_STORE, help="store of the embedded server (default: %(default)s)"
        )
        sp.add_argument("--out", type=Path, help="output folder (default: out/<scene id> or out/fleet)")
        sp.add_argument(
            "--uplink",
            choices=sorted(UPLINKS),
            default="delta8",
            help="what uploads carry (docs/client.md 'Bandwidth'): 8-bit deltas (default), lossless float16 deltas,"
            " or whole tiles every flush (the path before deltas)",
        )
        sp.add_argument(
            "--checkpoint", type=Path, help="model checkpoint (default: the one shipped in model/checkpoints)"
        )
        auth = sp.add_mutually_exclusive_group()
        auth.add_argument(
            "--token", help="bearer token for --server (default: $NMP_CLIENT_TOKEN; the embedded server mints its own)"
        )
        auth.add_argument(
            "--signing-key",
            type=Path,
            help="for --server: mint each vehicle a token with this Ed25519 private key (a test harness; a real"
            " vehicle gets a --token)",
        )

    r = sub.add_parser(
        "replay",
        help="replay one scene.json through one vehicle",
        description="Replay one scene.json through one vehicle: predictions, pictures, summary.json.",
        epilog=EXIT_CODES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    r.add_argument("scene", type=Path, help="path to scene.json")
    r.add_argument(
        "--writer",
        default="vehicle-0",
        help="the vehicle's id: the subject of the token the embedded server (or --signing-key) mints, which the"
        " commit log records (default: %(default)s)",
    )
    r.add_argument("--no-pictures", action="store_true", help="skip the per-frame PNGs")
    r.add_argument(
        "--vectors",
        action="store_true",
        help="also write each frame's local map as vectors: polylines (dividers, boundaries) and polygons"
        " (crossings) in the map frame, <out>/vectors/NNNNNN.geojson (docs/vectors.md)",
    )
    cache = r.add_mutually_exclusive_group()
    cache.add_argument(
        "--cache-dir",
        type=Path,
        metavar="DIR",
        help="keep the vehicle's tile cache and its upload spool (updates not yet committed) here between drives;"
        " tiles are revalidated with If-None-Match, spooled updates sent (default: 'cache' next to --store, i.e."
        " .nmp/cache, with the embedded server; .nmp/cache with --server)",
    )
    cache.add_argument(
        "--no-cache-dir",
        action="store_true",
        help="start with an empty tile cache, keep nothing: no upload spool either, so updates pending at exit"
        f" are lost (exit {EXIT_LOST})",
    )
    common(r)
    r.set_defaults(func=cmd_replay)

    f = sub.add_parser(
        "fleet",
        help="replay scenes with N vehicles at once, then audit the commit log",
        epilog=EXIT_CODES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    f.add_argument("scenes", type=Path, nargs="+", help="scene.json files; vehicle i drives scenes[i %% len]")
    f.add_argument("--vehicles", type=_positive_int, default=8, help="number of vehicles (default: %(default)s)")
    f.add_argument("--pictures", action="store_true", help="also write per-frame PNGs for every vehicle")
    f.add_argument(
        "--cache-dir",
        type=Path,
        metavar="DIR",
        help="keep each vehicle's tile cache and upload spool in DIR/<writer> between runs (default: none)",
    )
    common(f)
    f.set_defaults(func=cmd_fleet)

    e = sub.add_parser(
        "export-map",
        help="decode a map layer (the fleet's map) into Zarr, z/x/y PNG tiles and GeoJSON",
        description="Decode the prior of one map layer tile by tile with the model that wrote it, and write class"
        " probabilities (map.zarr), raster tiles (tiles/{z}/{x}/{y}.png) and vectors (map.geojson) into --out."
        " Incremental: a re-run decodes only tiles whose ETag (or a neighbour's) changed, and prints the count.",
    )
    e.add_argument("--server", help="tile service base URL (default: an embedded one over --store)")
    e.add_argument("--store", type=Path, default=DEFAULT_STORE, help="local tile store (default: %(default)s)")
    e.add_argument("--map", help="map id (default: the service's only map)")
    e.add_argument("--out", type=Path, default=Path("out/map"), help="export folder (default: %(default)s)")
    e.add_argument("--world", type=Path, help="world.json whose georeference puts the vectors in WGS84 lon/lat")
    e.add_argument("--halo", type=int, default=8, help="prior cells of each neighbour decoded with a tile (seams)")
    e.add_argument("--levels", type=int, default=3, help="PNG zoom levels below the native one")
    e.add_argument(
        "--orientations",
        type=_positive_int,
        default=12,
        help="decode each tile turned by this many angles and keep the surest (default: %(default)s; the decoder"
        " learnt on ego-aligned features, and a tile holds them turned by the writing car's heading); 1: as it lies",
    )
    e.add_argument("--checkpoint", type=Path, help="model checkpoint (default: the shipped one)")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    auth = e.add_mutually_exclusive_group()
    auth.add_argument("--token", help="bearer token with read scope for --server (default: $NMP_CLIENT_TOKEN)")
    auth.add_argument("--signing-key", type=Path, help="for --server: mint a read token with this Ed25519 key")
    e.set_defaults(func=cmd_export_map)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return args.func(args)
    except (SceneError, TokenFormatError, PathError, SpoolError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ClientError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_SERVICE


if __name__ == "__main__":
    sys.exit(main())
