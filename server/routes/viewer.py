"""The web map: a static page over the API at ``/viewer/``, with Leaflet from the install and an export's map.

Nothing here reads the store.  The page (``server/viewer/``) calls the documented endpoints itself with
the operator's token, which it asks for in a form, keeps in ``sessionStorage`` and sends as
``Authorization`` — never in a URL.  These routes only serve files::

    /viewer/                  index.html; 503 while Leaflet is not installed (``make viewer-assets``)
    /viewer/viewer.js, .css   the page's own code
    /viewer/leaflet/…         Leaflet's dist files from ``viewer_assets`` (default: the package's vendor/leaflet)
    /viewer/palette.json|css  the class colours (nmp.contract.palette)
    /viewer/config.json       what the page can show: whether an export folder is configured
    /viewer/export/…          that folder's tiles.json, z/x/y PNGs (204 where nothing was decoded) and
                              map.geojson, with reads' authentication (they show the fleet's map)
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, Response
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse

from nmp.contract.api import ErrorBody
from nmp.contract.palette import palette_css, palette_json
from nmp.server.auth import ReadAccess
from nmp.server.deps import SettingsDep
from nmp.server.settings import ServerSettings

VIEWER_PATH = "/viewer"
PAGE_DIR = Path(__file__).resolve().parent.parent / "viewer"
DEFAULT_ASSETS = PAGE_DIR / "vendor" / "leaflet"
LEAFLET_FILES = ("leaflet.js", "leaflet.css")
INSTALL_HINT = (
    "the web map's Leaflet files are not installed: run `make viewer-assets` in the repository (it fetches"
    " leaflet@1.9.4 from the npm registry and checks its pinned integrity), or point NMP_SERVER_VIEWER_ASSETS"
    " at a folder holding Leaflet's dist files (leaflet.js, leaflet.css, images/)"
)
# The page loads only its own origin's files and calls only its own API; no inline script, no framing.
PAGE_POLICY = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; connect-src 'self';"
    " base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
_PAGE_FILES = {
    "viewer.js": "text/javascript; charset=utf-8",
    "viewer.css": "text/css; charset=utf-8",
}
_LEAFLET_NAME = re.compile(r"^(leaflet\.(js|css)|images/[a-z0-9-]+\.png)$")
_COORD = r"^-?[0-9]{1,7}$"
_NO_CACHE = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"}

router = APIRouter(prefix=VIEWER_PATH, tags=["viewer"], include_in_schema=False)


def leaflet_dir(settings: ServerSettings) -> Path:
    return settings.viewer_assets or DEFAULT_ASSETS


def leaflet_installed(settings: ServerSettings) -> bool:
    folder = leaflet_dir(settings)
    return all((folder / name).is_file() for name in LEAFLET_FILES)


def _not_installed() -> JSONResponse:
    return JSONResponse(
        ErrorBody(error="viewer_not_installed", detail=INSTALL_HINT).model_dump(),
        status_code=503,
        headers={"Retry-After": "3600", **_NO_CACHE},
    )


def _not_found(detail: str) -> JSONResponse:
    return JSONResponse(ErrorBody(error="not_found", detail=detail).model_dump(), status_code=404)


@router.get("")
async def viewer_root() -> RedirectResponse:
    return RedirectResponse(VIEWER_PATH + "/", status_code=308)  # the page's relative URLs need the slash


@router.get("/", response_model=None)
async def page(settings: SettingsDep) -> Response:
    """The page; 503 with how to install Leaflet while it is missing (the page is nothing without it)."""
    if not leaflet_installed(settings):
        return _not_installed()
    headers = {**_NO_CACHE, "Content-Security-Policy": PAGE_POLICY, "Referrer-Policy": "no-referrer"}
    return HTMLResponse((PAGE_DIR / "index.html").read_text(), headers=headers)


@router.get("/config.json")
async def config(settings: SettingsDep) -> JSONResponse:
    export = settings.viewer_export
    return JSONResponse(
        {"export": export is not None and (export / "tiles" / "tiles.json").is_file()}, headers=_NO_CACHE
    )


@router.get("/palette.json")
async def palette() -> JSONResponse:
    return JSONResponse(palette_json())


@router.get("/palette.css")
async def palette_stylesheet() -> Response:
    return Response(palette_css(), media_type="text/css; charset=utf-8")


@router.get("/leaflet/{name:path}", response_model=None)
async def leaflet(name: str, settings: SettingsDep) -> Response:
    if not leaflet_installed(settings):
        return _not_installed()
    path = leaflet_dir(settings) / name
    if not _LEAFLET_NAME.match(name) or not path.is_file():
        return _not_found(f"no Leaflet file {name!r}")
    return FileResponse(path, headers={"Cache-Control": "public, max-age=86400"})


def _export_dir(settings: SettingsDep) -> Path | None:
    return settings.viewer_export


ExportDir = Annotated[Path | None, Depends(_export_dir)]
Coord = Annotated[str, PathParam(pattern=_COORD)]


@router.get("/export/tiles.json", dependencies=[ReadAccess], response_model=None)
async def export_tiles_json(export: ExportDir) -> Response:
    return _export_file(export, Path("tiles", "tiles.json"), "application/json")


@router.get("/export/map.geojson", dependencies=[ReadAccess], response_model=None)
async def export_geojson(export: ExportDir) -> Response:
    return _export_file(export, Path("map.geojson"), "application/geo+json")


@router.get("/export/map-frame.geojson", dependencies=[ReadAccess], response_model=None)
async def export_planar_geojson(export: ExportDir) -> Response:
    """A georeferenced export's vectors in map-frame metres (the page's frame); 404 for an export in the map frame."""
    return _export_file(export, Path("map-frame.geojson"), "application/geo+json")


@router.get("/export/tiles/{z}/{x}/{y}.png", dependencies=[ReadAccess], response_model=None)
async def export_png(export: ExportDir, z: Coord, x: Coord, y: Coord) -> Response:
    """A raster tile of the export; 204 where nothing was decoded (a viewer draws nothing, and logs no error)."""
    if export is None:
        return _not_found("no export folder is configured (nmp-server --viewer-export DIR)")
    path = export / "tiles" / str(int(z)) / str(int(x)) / f"{int(y)}.png"
    if not path.is_file():
        return Response(status_code=204, headers=_NO_CACHE)
    return FileResponse(path, media_type="image/png", headers=_NO_CACHE)


def _export_file(export: Path | None, rel: Path, media_type: str) -> Response:
    if export is None:
        return _not_found("no export folder is configured (nmp-server --viewer-export DIR)")
    path = export / rel
    if not path.is_file():
        return _not_found(f"the export folder has no {rel.as_posix()}")
    return FileResponse(path, media_type=media_type, headers=_NO_CACHE)


@router.get("/{name}", response_model=None)
async def static(name: str) -> Response:
    if name not in _PAGE_FILES:
        return _not_found(f"no viewer file {name!r}")
    return FileResponse(PAGE_DIR / name, media_type=_PAGE_FILES[name], headers=_NO_CACHE)
