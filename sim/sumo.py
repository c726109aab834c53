"""Import a SUMO ``.net.xml`` road network as a :class:`~sim.world.World`, and fetch the real ones of the SUMO wheel.

SUMO networks are lane-level: every directed ``<edge>`` holds ``<lane>`` children with a centreline
``shape`` ("x,y x,y ..."), a ``width`` (default 3.2 m) and permissions (``allow`` / ``disallow``
vehicle classes); lane index 0 is the outermost (kerb-side) lane.  Shapes are already in projected
metres (``<location netOffset>`` has been applied by netconvert), so they are the map frame as is.

What becomes what:

* **road surface**: every lane a road vehicle may use (normal and junction-internal lanes),
  buffered to its width with flat ends, unioned with the carriageway part of the ``<junction shape>``
  polygons (cut to the hull of the road lanes that meet there: no sidewalk corners); its rings are the
  **boundaries** (curbs).  Sidewalk, cycle, tram and rail lanes are not road.
* **dividers**: between adjacent road lanes of an edge (dashed; solid when the two lanes have
  different permissions, e.g. a bus lane), and between an edge and its opposite edge
  (``<neigh>``, or the edge with ``from``/``to`` swapped whose inner border coincides): solid.
  Lanes end at the junction shape, so dividers stop before junctions.
* **crossings**: ``function="crossing"`` edges across a road edge, each crossing lane buffered to its width.
* **road graph**: one :class:`~sim.world.RoadEdge` per normal edge with a road lane (a *street
  edge*), from its own node ``"<edge id>#in"`` to its own node ``"<edge id>#out"``; its centreline is
  the middle of the edge's road lanes, its speed the middle lane's ``speed``.  Street edges are
  joined only by *connector* edges, one per ``<connection>`` between road lanes of two street edges
  (deduplicated per pair of edges), from ``"<from>#out"`` to ``"<to>#in"``: the turn SUMO allows,
  along its junction-internal lane(s) (``via``, followed through chained internal lanes), so a route
  never jumps across a merged junction and never takes a turn SUMO forbids.  U-turns (``dir="t"``)
  are kept only where they are an edge's only way on (a dead end).  :func:`is_connector` tells the
  two kinds apart; :func:`street_length_m` is the road length without connectors.

Corrupt input (not XML, truncated, no ``<net>``, no edges, a lane without ``shape``, a number
that is not one) raises :class:`~sim.errors.NetFormatError` naming the file and the element,
attribute or line; degenerate geometry (a lane of fewer than two points or zero length, an invalid
junction polygon) is skipped or repaired and counted in :class:`ImportStats`.
"""

from __future__ import annotations

import gzip
import hashlib
import logging
import os
import re
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
import zipfile
import zlib
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np
import shapely
from shapely.geometry import LineString, MultiLineString, Polygon

from nmp.maps.surface import buffer_polyline, polygons_of, surface_to_world_parts
from nmp.maps.world import GeoReference, Line, RoadEdge, World
from nmp.sim.errors import FetchError, NetFormatError, WorldNotFoundError

__all__ = [
    "BERLIN_ATTRIBUTION",
    "BERLIN_MAP_ID",
    "SUMO_VERSION",
    "ImportStats",
    "REAL_NETS",
    "NetLocation",
    "RealNet",
    "SumoConnection",
    "SumoEdge",
    "SumoJunction",
    "SumoLane",
    "SumoNet",
    "default_cache_dir",
    "fetch_berlin_net",
    "fetch_real_net",
    "fetch_real_nets",
    "is_connector",
    "load_berlin",
    "load_real_net",
    "load_sumo_net",
    "net_to_world",
    "parse_sumo_net",
    "real_net",
    "street_length_m",
]

log = logging.getLogger(__name__)

#: The eclipse-sumo release whose wheel ships the Berlin network; pinned so the map never changes under us.
SUMO_VERSION = "1.28.0"
#: Where the network lies inside the wheel.
BERLIN_MEMBER = "sumo/tools/game/DRT/osm.net.xml"
#: SHA-256 of that file in eclipse-sumo 1.28.0 (measured), checked after extraction.
BERLIN_SHA256 = "dcc30bd0cb98d30ac04f12f49d62bfcb91e056f632aea9c505f1b5a0dccef638"
BERLIN_MAP_ID = "berlin-se"
BERLIN_ATTRIBUTION = (
    "Road network: © OpenStreetMap contributors, ODbL 1.0 (openstreetmap.org/copyright); "
    f"converted by Eclipse SUMO netconvert, from eclipse-sumo {SUMO_VERSION} tools/game/DRT/osm.net.xml"
)
OSM_ATTRIBUTION = "Road network: © OpenStreetMap contributors, ODbL 1.0 (openstreetmap.org/copyright)"

DEFAULT_LANE_WIDTH_M = 3.2  # SUMO's default when a lane has no width attribute
DEFAULT_CROSSING_WIDTH_M = 4.0  # netconvert's default crossing width
DEFAULT_SPEED_MPS = 13.89

#: Road-graph node ids: a street edge runs from ``edge_id + NODE_IN`` to ``edge_id + NODE_OUT``; a
#: connector from ``from_edge + NODE_OUT`` to ``to_edge + NODE_IN``.
NODE_IN, NODE_OUT = "#in", "#out"
U_TURN = "t"  # SUMO's <connection dir> of a turnaround

#: SUMO vehicle classes that drive on a road carriageway; a lane open to none of them is not road.
ROAD_VCLASSES = frozenset(
    {
        "private",
        "emergency",
        "authority",
        "army",
        "vip",
        "passenger",
        "hov",
        "taxi",
        "bus",
        "coach",
        "delivery",
        "truck",
        "trailer",
        "motorcycle",
        "moped",
        "evehicle",
    }
)


# ----------------------------------------------------------------------------- parsed network


@dataclass(frozen=True)
class NetLocation:
    """``<location>``: the offset netconvert added to projected coordinates, and the projection."""

    net_offset: tuple[float, float] = (0.0, 0.0)
    conv_boundary: tuple[float, float, float, float] | None = None
    proj: str = ""


@dataclass
class SumoLane:
    id: str
    index: int
    shape: np.ndarray  # (N, 2) metres
    width_m: float
    speed_mps: float
    road: bool  # open to a road vehicle class
    permissions: tuple[str, str]  # raw (allow, disallow), to tell lanes of different use apart
    neigh: str | None = None  # the opposite-direction lane, when netconvert wrote one

    @property
    def degenerate(self) -> bool:
        return len(self.shape) < 2 or float(np.linalg.norm(np.diff(self.shape, axis=0), axis=1).sum()) <= 1e-6


@dataclass
class SumoEdge:
    id: str
    function: str  # "normal", "internal", "crossing", "walkingarea", "connector"
    from_node: str | None
    to_node: str | None
    lanes: list[SumoLane] = field(default_factory=list)
    crossing_edges: tuple[str, ...] = ()

    def road_lanes(self) -> list[SumoLane]:
        """Non-degenerate road lanes, kerb side first."""
        return sorted((ln for ln in self.lanes if ln.road and not ln.degenerate), key=lambda ln: ln.index)


@dataclass(frozen=True)
class SumoConnection:
    """``<connection>``: lane ``from_lane`` of edge ``from_edge`` may continue into lane ``to_lane`` of
    ``to_edge``, through the junction-internal lane ``via`` (``None`` when the connection has none)."""

    from_edge: str
    to_edge: str
    from_lane: int
    to_lane: int
    via: str | None = None
    dir: str = ""


@dataclass
class SumoJunction:
    id: str
    type: str
    shape: np.ndarray | None  # (N, 2), None when absent
    lanes: tuple[str, ...]  # incoming and internal lanes


@dataclass
class ImportStats:
    edges: int = 0
    lanes: int = 0
    non_road_lanes: int = 0
    degenerate_lanes: int = 0
    repaired_polygons: int = 0
    skipped_crossings: int = 0
    connections: int = 0  # <connection> elements read
    connectors: int = 0  # road-graph connector edges built from them
    straight_connectors: int = 0  # connectors without a usable internal-lane shape: a straight segment
    dropped_u_turns: int = 0  # (from, to) pairs only joined by a U-turn, dropped: the edge had another way on


@dataclass
class SumoNet:
    path: Path
    location: NetLocation
    lefthand: bool
    edges: dict[str, SumoEdge]
    junctions: list[SumoJunction]
    osm_derived: bool
    stats: ImportStats
    connections: list[SumoConnection] = field(default_factory=list)


# ----------------------------------------------------------------------------- parsing


class _Reader:
    """Attribute access that names the file and element in every error."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def error(self, where: str, what: str) -> NetFormatError:
        return NetFormatError(f"{self.path}: {where}: {what}")

    def required(self, el: ET.Element, name: str, where: str) -> str:
        value = el.get(name)
        if value is None:
            raise self.error(where, f"missing attribute '{name}'")
        return value

    def number(self, el: ET.Element, name: str, where: str, default: float) -> float:
        value = el.get(name)
        if value is None:
            return default
        try:
            out = float(value)
        except ValueError:
            raise self.error(where, f"attribute '{name}' is not a number: {value!r}") from None
        if not np.isfinite(out):
            raise self.error(where, f"attribute '{name}' is not finite: {value!r}")
        return out

    def points(self, text: str, name: str, where: str) -> np.ndarray:
        """Parse a SUMO position list ``"x,y x,y"`` (``x,y,z`` allowed; z dropped) to ``(N, 2)``."""
        try:
            pts = [tuple(map(float, tok.split(",")))[:2] for tok in text.split()]
        except ValueError:
            raise self.error(where, f"attribute '{name}' is not a list of 'x,y' positions: {_clip(text)!r}") from None
        if any(len(p) != 2 for p in pts):
            raise self.error(where, f"attribute '{name}' is not a list of 'x,y' positions: {_clip(text)!r}")
        arr = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(arr).all():
            raise self.error(where, f"attribute '{name}' has a non-finite position: {_clip(text)!r}")
        return arr


def _clip(text: str, n: int = 60) -> str:
    return text if len(text) <= n else text[:n] + "…"


def _is_road(allow: str | None, disallow: str | None) -> bool:
    if allow is not None:
        classes = set(allow.split())
        return "all" in classes or bool(classes & ROAD_VCLASSES)
    if disallow is not None:
        classes = set(disallow.split())
        return "all" not in classes and bool(ROAD_VCLASSES - classes)
    return True  # no restriction: every class may use it


def _open(path: Path) -> IO[bytes]:
    with open(path, "rb") as f:
        magic = f.read(2)
    return gzip.open(path, "rb") if magic == b"\x1f\x8b" else open(path, "rb")


def _sniff_osm(path: Path) -> bool:
    """netconvert writes its configuration as a comment at the top; an OSM import names its osm-files there."""
    try:
        with _open(path) as f:
            head = f.read(16384)
    except (OSError, EOFError, zlib.error):
        return False
    return b"<osm-files" in head or b"osmNetconvert" in head


def parse_sumo_net(path: str | os.PathLike[str]) -> SumoNet:
    """Read a ``.net.xml`` (or ``.net.xml.gz``) into plain records; no geometry is built yet."""
    path = Path(path)
    if not path.is_file():
        raise WorldNotFoundError(f"{path}: no such SUMO network file")
    rd = _Reader(path)
    stats = ImportStats()
    edges: dict[str, SumoEdge] = {}
    junctions: list[SumoJunction] = []
    connections: list[SumoConnection] = []
    location = NetLocation()
    lefthand = False
    root: ET.Element | None = None
    edge: SumoEdge | None = None
    try:
        with _open(path) as f:
            for event, el in ET.iterparse(f, events=("start", "end")):
                tag = el.tag.rpartition("}")[2]  # tolerate a default XML namespace
                if event == "start":
                    if root is None:
                        root = el
                        if tag != "net":
                            raise rd.error(f"root element <{tag}>", "not a SUMO network (expected <net>)")
                        lefthand = el.get("lefthand", "false").lower() == "true"
                    elif tag == "edge":
                        eid = rd.required(el, "id", "<edge>")
                        function = el.get("function", "normal")
                        edge = SumoEdge(
                            eid,
                            function,
                            el.get("from"),
                            el.get("to"),
                            crossing_edges=tuple(el.get("crossingEdges", "").split()),
                        )
                        if function == "normal" and (edge.from_node is None or edge.to_node is None):
                            missing = "from" if edge.from_node is None else "to"
                            raise rd.error(f"<edge id='{eid}'>", f"missing attribute '{missing}'")
                    continue
                # end events
                if tag == "lane" and edge is not None:
                    edge.lanes.append(_lane(rd, el, edge))
                elif tag == "edge" and edge is not None:
                    edges[edge.id] = edge
                    edge = None
                    el.clear()
                elif tag == "junction":
                    jid = rd.required(el, "id", "<junction>")
                    where = f"<junction id='{jid}'>"
                    shape = el.get("shape")
                    junctions.append(
                        SumoJunction(
                            jid,
                            el.get("type", ""),
                            rd.points(shape, "shape", where) if shape else None,
                            tuple(el.get("incLanes", "").split()) + tuple(el.get("intLanes", "").split()),
                        )
                    )
                    el.clear()
                elif tag == "location":
                    location = _location(rd, el)
                elif tag == "connection":
                    connections.append(_connection(rd, el))
                    el.clear()
                elif tag in ("tlLogic", "roundabout", "type", "request"):
                    el.clear()
                if root is not None and el is not root and tag in ("edge", "junction", "connection", "tlLogic"):
                    root.clear()  # drop finished top-level elements: memory stays flat on big nets
    except ET.ParseError as err:
        line, col = err.position
        reason = re.sub(r": line \d+, column \d+$", "", err.msg)
        raise NetFormatError(f"{path}: line {line}, column {col}: not well-formed XML ({reason})") from None
    except (EOFError, gzip.BadGzipFile, zlib.error) as err:
        raise NetFormatError(f"{path}: truncated or corrupt gzip stream ({err})") from None
    if root is None:
        raise NetFormatError(f"{path}: empty file")
    if not edges:
        raise NetFormatError(f"{path}: no <edge> elements: not a road network")
    stats.edges = sum(1 for e in edges.values() if e.function == "normal")
    stats.connections = len(connections)
    for e in edges.values():
        for ln in e.lanes:
            stats.lanes += 1
            stats.non_road_lanes += not ln.road
            stats.degenerate_lanes += ln.road and ln.degenerate
    return SumoNet(path, location, lefthand, edges, junctions, _sniff_osm(path), stats, connections)


def _lane(rd: _Reader, el: ET.Element, edge: SumoEdge) -> SumoLane:
    lid = el.get("id") or f"{edge.id}_?"
    where = f"<lane id='{lid}'> of <edge id='{edge.id}'>"
    if el.get("id") is None:
        raise rd.error(where, "missing attribute 'id'")
    shape = rd.points(rd.required(el, "shape", where), "shape", where)
    default_width = DEFAULT_CROSSING_WIDTH_M if edge.function == "crossing" else DEFAULT_LANE_WIDTH_M
    width = rd.number(el, "width", where, default_width)
    if width <= 0:  # SUMO writes -1 for "default"
        width = default_width
    neigh = el.find("neigh")
    allow, disallow = el.get("allow"), el.get("disallow")
    return SumoLane(
        id=lid,
        index=int(rd.number(el, "index", where, len(edge.lanes))),
        shape=shape,
        width_m=width,
        speed_mps=rd.number(el, "speed", where, DEFAULT_SPEED_MPS),
        road=_is_road(allow, disallow),
        permissions=(allow or "", disallow or ""),
        neigh=neigh.get("lane") if neigh is not None else None,
    )


def _connection(rd: _Reader, el: ET.Element) -> SumoConnection:
    where = f"<connection from='{el.get('from', '?')}' to='{el.get('to', '?')}'>"
    src, dst = rd.required(el, "from", where), rd.required(el, "to", where)
    lanes = []
    for name in ("fromLane", "toLane"):
        text = rd.required(el, name, where)
        if not text.strip().isdigit():
            raise rd.error(where, f"attribute '{name}' is not a lane index: {_clip(text)!r}")
        lanes.append(int(text))
    return SumoConnection(src, dst, lanes[0], lanes[1], el.get("via") or None, el.get("dir", ""))


def _location(rd: _Reader, el: ET.Element) -> NetLocation:
    where = "<location>"
    off = rd.points(el.get("netOffset", "0,0"), "netOffset", where)
    conv = el.get("convBoundary")
    boundary = None
    if conv:
        try:
            vals = tuple(float(v) for v in conv.split(","))
        except ValueError:
            raise rd.error(where, f"attribute 'convBoundary' is not 'x0,y0,x1,y1': {conv!r}") from None
        if len(vals) != 4:
            raise rd.error(where, f"attribute 'convBoundary' is not 'x0,y0,x1,y1': {conv!r}")
        boundary = vals
    return NetLocation(
        (float(off[0, 0]), float(off[0, 1])) if len(off) else (0.0, 0.0), boundary, el.get("projParameter", "")
    )


# ----------------------------------------------------------------------------- geometry


def _as_points(geom: LineString | MultiLineString) -> np.ndarray | None:
    if geom.is_empty:
        return None
    if isinstance(geom, MultiLineString):
        geom = max(geom.geoms, key=lambda g: g.length)
    pts = np.asarray(geom.coords, dtype=np.float64)
    return pts if len(pts) >= 2 else None


def _border(lane: SumoLane, side: float) -> np.ndarray | None:
    """A lane's border line: ``side`` +1 = its left edge, -1 = its right edge (in its direction of travel)."""
    geom = LineString(lane.shape).offset_curve(side * lane.width_m / 2, join_style="mitre", mitre_limit=2.0)
    pts = _as_points(geom)
    if pts is None:
        return None
    # offset_curve keeps the direction in shapely 2, but guard anyway: dividers run with the lane.
    if np.linalg.norm(pts[0] - lane.shape[0]) > np.linalg.norm(pts[-1] - lane.shape[0]):
        pts = pts[::-1]
    return pts


def _between(a: SumoLane, b: SumoLane, toward_b: float) -> np.ndarray | None:
    """The line half-way between two adjacent lanes' centrelines.

    netconvert offsets all lanes of an edge from one shape, so lanes usually share their vertex
    count and the pointwise mean is exact; otherwise ``a``'s border toward ``b`` is used.
    """
    if len(a.shape) == len(b.shape) and np.linalg.norm(a.shape[0] - b.shape[0]) < a.width_m + b.width_m:
        return (a.shape + b.shape) / 2.0
    return _border(a, toward_b)


def _mean_distance(points: np.ndarray, other: LineString) -> float:
    return float(np.median(shapely.distance(shapely.points(points), other)))


def net_to_world(net: SumoNet, *, map_id: str, attribution: str = "", all_u_turns: bool = False) -> World:
    """Build the vector map and road graph from a parsed network.

    ``all_u_turns`` keeps every U-turn connection in the graph; by default a U-turn is kept only
    where it is the edge's only way on, as :func:`sim.drive.successors` avoids them.
    """
    stats = net.stats
    left = -1.0 if net.lefthand else 1.0  # the side of a lane that faces the opposite direction
    strips: dict[str, Polygon] = {}  # road lane id -> its strip, normal and junction-internal lanes
    for e in net.edges.values():
        if e.function in ("normal", "internal"):
            for ln in e.road_lanes():
                strip = buffer_polyline(ln.shape, ln.width_m / 2)
                if strip is not None:
                    strips[ln.id] = strip
    # Lanes meeting at each junction: incoming and internal ones it lists, and outgoing ones from the edges.
    meeting: dict[str, list[str]] = defaultdict(list)
    for j in net.junctions:
        meeting[j.id].extend(j.lanes)
    for e in net.edges.values():
        if e.function == "normal":
            for node in (e.from_node, e.to_node):
                meeting[node or ""].extend(ln.id for ln in e.lanes)
    pieces: list[Polygon] = list(strips.values())
    for j in net.junctions:
        pieces.extend(_junction_surface(j, [strips[lid] for lid in meeting[j.id] if lid in strips], stats))
    if not pieces:
        raise NetFormatError(f"{net.path}: no lane open to road vehicles: nothing to build a road surface from")
    _, road_surface, boundaries = surface_to_world_parts(pieces)

    normal = {eid: e for eid, e in net.edges.items() if e.function == "normal"}
    by_ends: dict[tuple[str | None, str | None], list[SumoEdge]] = defaultdict(list)
    lane_edge: dict[str, SumoEdge] = {}
    for e in normal.values():
        by_ends[(e.from_node, e.to_node)].append(e)
        for ln in e.lanes:
            lane_edge[ln.id] = e

    dividers: list[Line] = []
    graph: list[RoadEdge] = []
    street_lanes: dict[str, list[SumoLane]] = {}  # street edge id -> its road lanes, kerb side first
    streets: dict[str, RoadEdge] = {}  # street edge id -> its graph edge
    done_pairs: set[frozenset[str]] = set()
    for e in normal.values():
        lanes = e.road_lanes()
        if not lanes:
            continue
        for a, b in zip(lanes, lanes[1:], strict=False):
            if b.index != a.index + 1:
                continue  # a non-road lane (bike, tram) lies between: no paint between cars here
            mid = _between(a, b, left)
            if mid is not None:
                dividers.append(Line(mid, dashed=a.permissions == b.permissions))
        centre = _centre_divider(e, lanes[-1], left, by_ends, lane_edge, done_pairs)
        if centre is not None:
            dividers.append(Line(centre, dashed=False))
        streets[e.id] = _graph_edge(e, lanes, left)
        street_lanes[e.id] = lanes
    graph.extend(streets.values())
    graph.extend(_connectors(net, street_lanes, streets, all_u_turns))

    crossings: list[np.ndarray] = []
    for e in net.edges.values():
        if e.function != "crossing":
            continue
        if e.crossing_edges and not any(
            any(ln.road for ln in normal[c].lanes) for c in e.crossing_edges if c in normal
        ):
            stats.skipped_crossings += 1  # a crossing over a cycle track or tramway only
            continue
        for ln in e.lanes:
            strip = None if ln.degenerate else buffer_polyline(ln.shape, ln.width_m / 2)
            if strip is None:
                stats.skipped_crossings += 1
                continue
            crossings.append(np.asarray(strip.exterior.coords, dtype=np.float64)[:-1])

    if not graph:
        raise NetFormatError(f"{net.path}: no normal <edge> has a lane open to road vehicles")
    return World(
        map_id=map_id,
        dividers=dividers,
        crossings=crossings,
        boundaries=boundaries,
        road_surface=road_surface,
        edges=graph,
        attribution=attribution,
        georef=_georef(net.location),
    )


def _georef(location: NetLocation) -> GeoReference | None:
    """The map frame's place on the Earth: netconvert shifted projected coordinates by ``netOffset``."""
    if not location.proj or location.proj == "!":  # "!": netconvert's "no projection"
        return None
    ox, oy = location.net_offset
    return GeoReference(location.proj, (-ox, -oy))


def _junction_surface(j: SumoJunction, own: list[Polygon], stats: ImportStats) -> list[Polygon]:
    """The carriageway part of a junction's polygon, given the strips of the road lanes that meet there.

    A ``<junction shape>`` also covers the sidewalk corners (pedestrian walking areas).  The
    carriageway is the convex hull of the road lanes that meet there (incoming and outgoing
    lanes clipped to the junction, and the internal turning lanes), so the polygon is cut to that hull.
    """
    if j.shape is None or len(j.shape) < 3:
        return []
    if not own:
        return []  # a footpath or rail junction
    poly = Polygon(j.shape)
    if not poly.is_valid:
        stats.repaired_polygons += 1
        poly = shapely.union_all(polygons_of(poly))
    if poly.is_empty:
        return []
    near = shapely.union_all([s.intersection(poly.buffer(1.0)) for s in own])
    area = poly.intersection(near.convex_hull)
    return [p for p in polygons_of(area) if p.area >= 1.0]


def _centre_divider(
    e: SumoEdge,
    inner: SumoLane,
    left: float,
    by_ends: dict[tuple[str | None, str | None], list[SumoEdge]],
    lane_edge: dict[str, SumoEdge],
    done: set[frozenset[str]],
) -> np.ndarray | None:
    """The solid line between ``e`` and its opposite edge, once per pair; ``None`` without one."""
    border = _border(inner, left)
    if border is None:
        return None
    candidates = []
    if inner.neigh and inner.neigh in lane_edge:
        candidates.append(lane_edge[inner.neigh])
    candidates.extend(by_ends.get((e.to_node, e.from_node), []))
    for opp in candidates:
        if opp.id == e.id:
            continue
        opp_lanes = opp.road_lanes()
        if not opp_lanes:
            continue
        opp_border = _border(opp_lanes[-1], left)
        # Same road only if the two inner borders coincide (a dual carriageway with a median does not).
        if opp_border is None or _mean_distance(border, LineString(opp_border)) > 1.0:
            continue
        pair = frozenset((e.id, opp.id))
        if pair in done:
            return None
        done.add(pair)
        return border
    return None


def _graph_edge(e: SumoEdge, lanes: list[SumoLane], left: float) -> RoadEdge:
    n = len(lanes)
    mid = lanes[n // 2]
    if n % 2 == 1:
        centre = mid.shape
    else:
        centre = _between(lanes[n // 2 - 1], mid, left)
        centre = mid.shape if centre is None else centre
    return RoadEdge(e.id + NODE_IN, e.id + NODE_OUT, centre.copy(), lanes=n, speed_mps=mid.speed_mps)


def _connectors(
    net: SumoNet, street_lanes: dict[str, list[SumoLane]], streets: dict[str, RoadEdge], all_u_turns: bool
) -> list[RoadEdge]:
    """One connector per (from, to) pair of street edges that a ``<connection>`` between road lanes joins.

    Of a pair's lane-to-lane connections the one nearest the middle of both edges is taken (the
    street centrelines run there).  Its centreline: the end of the from lane, the shapes of the
    internal lanes from ``via`` on (an internal lane continues through another one where its own
    ``<connection>`` has a ``via``: a left turn waiting inside the junction), the start of the to
    lane.  Without a usable internal-lane shape it is the straight segment between the two lanes.
    """
    stats = net.stats
    stats.connectors = stats.straight_connectors = stats.dropped_u_turns = 0  # describe the latest build
    lane_by_id: dict[str, SumoLane] = {}
    edge_of_lane: dict[str, str] = {}
    for e in net.edges.values():
        for ln in e.lanes:
            lane_by_id[ln.id] = ln
            edge_of_lane[ln.id] = e.id
    rank = {eid: {ln.index: (k, len(lanes)) for k, ln in enumerate(lanes)} for eid, lanes in street_lanes.items()}
    inner: dict[tuple[str, int, str], SumoConnection] = {}  # (internal edge, lane, to edge) -> its onward connection
    pairs: dict[tuple[str, str], list[SumoConnection]] = defaultdict(list)
    for c in net.connections:
        src = net.edges.get(c.from_edge)
        if src is not None and src.function == "internal":
            inner.setdefault((c.from_edge, c.from_lane, c.to_edge), c)
        elif c.from_lane in rank.get(c.from_edge, {}) and c.to_lane in rank.get(c.to_edge, {}):
            pairs[(c.from_edge, c.to_edge)].append(c)

    def off_middle(c: SumoConnection) -> float:
        (i, n), (j, m) = rank[c.from_edge][c.from_lane], rank[c.to_edge][c.to_lane]
        return abs(i - (n - 1) / 2) + abs(j - (m - 1) / 2)

    way_on: set[str] = set()  # edges with a connection that is not a U-turn
    for (src_id, _), conns in pairs.items():
        if any(c.dir != U_TURN for c in conns):
            way_on.add(src_id)
    out: list[RoadEdge] = []
    for (src_id, dst_id), conns in pairs.items():
        if not all_u_turns and src_id in way_on and all(c.dir == U_TURN for c in conns):
            stats.dropped_u_turns += 1
            continue
        c = min(conns, key=off_middle)  # min() keeps the first of equals: file order, deterministic
        src_lane = street_lanes[src_id][rank[src_id][c.from_lane][0]]
        dst_lane = street_lanes[dst_id][rank[dst_id][c.to_lane][0]]
        chain = _via_chain(c, lane_by_id, edge_of_lane, inner)
        shapes = [ln.shape for ln in chain if not ln.degenerate]
        speed = min((ln.speed_mps for ln in chain), default=min(src_lane.speed_mps, dst_lane.speed_mps))
        centre = _clean_polyline([src_lane.shape[-1:], *shapes, dst_lane.shape[:1]])
        if not shapes or centre is None:
            stats.straight_connectors += 1
            centre = _clean_polyline([src_lane.shape[-1:], dst_lane.shape[:1]])
        if centre is None:  # the two lanes touch: join the street centrelines instead
            centre = _clean_polyline([streets[src_id].centerline[-1:], streets[dst_id].centerline[:1]])
        if centre is None:  # they touch too: a zero-length joint keeps the graph connected
            centre = np.repeat(streets[src_id].centerline[-1:], 2, axis=0)
        out.append(RoadEdge(src_id + NODE_OUT, dst_id + NODE_IN, centre, lanes=1, speed_mps=speed))
    stats.connectors = len(out)
    return out


def _via_chain(
    c: SumoConnection,
    lane_by_id: dict[str, SumoLane],
    edge_of_lane: dict[str, str],
    inner: dict[tuple[str, int, str], SumoConnection],
) -> list[SumoLane]:
    """The internal lanes a connection runs through: ``via``, then each one's onward ``via``, in order."""
    chain: list[SumoLane] = []
    via = c.via
    while via is not None and via in lane_by_id and len(chain) < 16:  # 16: a loop in corrupt input ends
        ln = lane_by_id[via]
        if any(ln is seen for seen in chain):
            break
        chain.append(ln)
        onward = inner.get((edge_of_lane[via], ln.index, c.to_edge))
        via = onward.via if onward is not None else None
    return chain


def _clean_polyline(parts: list[np.ndarray], tol: float = 0.01) -> np.ndarray | None:
    """Concatenate point arrays, dropping points within ``tol`` of the previous one; ``None`` if < 2 remain."""
    pts = np.concatenate([p.reshape(-1, 2) for p in parts])
    keep = [pts[0]]
    for p in pts[1:]:
        if np.linalg.norm(p - keep[-1]) > tol:
            keep.append(p)
    return np.asarray(keep, dtype=np.float64) if len(keep) >= 2 else None


def is_connector(edge: RoadEdge) -> bool:
    """Whether a road-graph edge of an imported SUMO network is a connector (a turn through a junction)."""
    return edge.start.endswith(NODE_OUT) and edge.end.endswith(NODE_IN)


def street_length_m(world: World) -> float:
    """Length of the road graph without connectors: each street edge (one direction of a street) once.

    For a SUMO world this is what :meth:`World.road_length_m` measured before connectors existed;
    for a world without connectors (a procedural city) it equals ``road_length_m()``.
    """
    return sum(e.length_m for e in world.edges if not is_connector(e))


# ----------------------------------------------------------------------------- public entry points


def _default_map_id(path: Path) -> str:
    name = re.sub(r"(\.net)?\.xml(\.gz)?$", "", path.name)
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-") or "sumo"


def load_sumo_net(path: str | os.PathLike[str], *, map_id: str | None = None, attribution: str | None = None) -> World:
    """Import any SUMO ``.net.xml`` (or ``.net.xml.gz``) as a World in the network's own metric frame.

    ``map_id`` defaults to the file name without ``.net.xml``; ``attribution`` defaults to the
    OpenStreetMap credit when netconvert's header says the network came from OSM, else ``""``.
    """
    net = parse_sumo_net(path)
    if attribution is None:
        attribution = OSM_ATTRIBUTION if net.osm_derived else ""
    world = net_to_world(net, map_id=map_id or _default_map_id(net.path), attribution=attribution)
    s = net.stats
    log.info(
        "%s: %d edges, %d lanes (%d not road, %d degenerate), %d crossings skipped",
        net.path,
        s.edges,
        s.lanes,
        s.non_road_lanes,
        s.degenerate_lanes,
        s.skipped_crossings,
    )
    return world


def default_cache_dir() -> Path:
    """``$NMP_CACHE`` if set, else ``~/.cache/nmp``."""
    env = os.environ.get("NMP_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "nmp"


@dataclass(frozen=True)
class RealNet:
    """A real (OpenStreetMap-derived) road network shipped inside the pinned eclipse-sumo wheel.

    ``member`` is its path in the wheel (a ``.gz`` member is stored decompressed); ``sha256`` is that
    of the network XML itself (after decompression), measured on eclipse-sumo :data:`SUMO_VERSION`.
    """

    name: str  # the world name: ``nmp-sim dataset --world NAME``, a training config's ``world = "NAME"``
    member: str
    sha256: str
    map_id: str
    attribution: str
    trainable: bool  # False: a test set, never trained on (``berlin``)
    about: str = ""

    def cache_path(self, cache_dir: str | os.PathLike[str] | None = None) -> Path:
        """``<cache>/eclipse-sumo-<version>/<member less sumo/tools/game/ and .gz>``."""
        cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        rel = self.member.removeprefix(_GAME_DIR).removesuffix(".gz")
        return cache / f"eclipse-sumo-{SUMO_VERSION}" / rel


_GAME_DIR = "sumo/tools/game/"


def _credit(member: str, tool: str) -> str:
    where = member.removeprefix("sumo/")
    return f"{OSM_ATTRIBUTION}; converted by Eclipse SUMO {tool}, from eclipse-sumo {SUMO_VERSION} {where}"


#: The real networks of the wheel, by world name.  One fetch extracts all of them (one ~150 MB download).
REAL_NETS: dict[str, RealNet] = {
    net.name: net
    for net in (
        RealNet(
            "berlin",
            BERLIN_MEMBER,
            BERLIN_SHA256,
            BERLIN_MAP_ID,
            BERLIN_ATTRIBUTION,
            trainable=False,
            about="south-east Berlin (Adlershof), the real-road test set: never trained on",
        ),
        RealNet(
            "braunschweig",
            "sumo/tools/game/bs3d/bs.net.xml",
            "5785a0d4851a7a664d1e9a600e96fff14962a8bc5d51597a405e84dddd968ed2",
            "braunschweig-bs3d",
            _credit("sumo/tools/game/bs3d/bs.net.xml", "netconvert"),
            trainable=True,
            about="Braunschweig city streets, about 1.6 km x 1.1 km of roads; no pedestrian crossings",
        ),
        RealNet(
            "a10-motorway",
            "sumo/tools/game/A10KW/osm.net.xml",
            "754c47310df312754c8f00046779e2068dad57c018d731fd173e4b5b5884ea01",
            "a10-kw",
            _credit("sumo/tools/game/A10KW/osm.net.xml", "netconvert and netedit"),
            trainable=True,
            about="the A10 motorway junction near Koenigs Wusterhausen with its ramps and service roads; "
            "no pedestrian crossings",
        ),
    )
}


def real_net(name: str) -> RealNet:
    """The registered network called ``name``; :class:`~sim.errors.WorldNotFoundError` naming the others if none."""
    try:
        return REAL_NETS[name]
    except KeyError:
        raise WorldNotFoundError(f"no real network {name!r}; registered: {', '.join(REAL_NETS)}") from None


def fetch_real_net(name: str, cache_dir: str | os.PathLike[str] | None = None, *, timeout_s: float = 900.0) -> Path:
    """Path of the registered network ``name``, fetching the wheel on first use (:func:`fetch_real_nets`)."""
    target = real_net(name).cache_path(cache_dir)
    if target.is_file():
        return target
    return fetch_real_nets(cache_dir, timeout_s=timeout_s)[name]


def fetch_real_nets(cache_dir: str | os.PathLike[str] | None = None, *, timeout_s: float = 900.0) -> dict[str, Path]:
    """Paths of every registered network (:data:`REAL_NETS`), downloading the wheel once if any is missing.

    Runs ``python -m pip download --no-deps --only-binary=:all: eclipse-sumo==SUMO_VERSION`` into a
    temporary folder (pip's own index configuration applies; the wheel is ~150 MB), extracts every
    registered network not yet cached, checks each one's SHA-256, and deletes the wheel.  Every member
    that checks out is written (atomically) even when another fails; then any failure raises
    :class:`~sim.errors.FetchError` naming the members at fault.
    """
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    paths = {name: net.cache_path(cache) for name, net in REAL_NETS.items()}
    missing = [name for name, path in paths.items() if not path.is_file()]
    if not missing:
        return paths
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache, prefix="sumo-wheel-") as tmp:
        wheel = _download_wheel(Path(tmp), timeout_s)
        _extract_members(wheel, [REAL_NETS[name] for name in missing], cache)
    return paths


def _download_wheel(dest: Path, timeout_s: float) -> Path:
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "download",
        "--no-deps",
        "--only-binary=:all:",
        f"eclipse-sumo=={SUMO_VERSION}",
        "-d",
        str(dest),
    ]
    log.info("downloading eclipse-sumo %s (~150 MB) to extract its real road networks", SUMO_VERSION)
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    except (OSError, subprocess.TimeoutExpired) as err:
        raise FetchError(f"pip download eclipse-sumo=={SUMO_VERSION} failed: {err}") from None
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        raise FetchError(f"pip download eclipse-sumo=={SUMO_VERSION} failed: " + " | ".join(tail))
    wheels = sorted(dest.glob("eclipse_sumo-*.whl"))
    if not wheels:
        raise FetchError(f"pip download eclipse-sumo=={SUMO_VERSION} left no wheel in {dest}")
    return wheels[0]


def _extract_members(wheel: Path, nets: list[RealNet], cache: Path) -> None:
    problems: list[str] = []
    try:
        with zipfile.ZipFile(wheel) as zf:
            names = set(zf.namelist())
            for net in nets:
                plain = net.member.removesuffix(".gz")
                member = next((n for n in (net.member, plain, plain + ".gz") if n in names), None)
                if member is None:
                    problems.append(f"no {net.member} inside")
                    continue
                data = zf.read(member)
                if member.endswith(".gz"):
                    data = gzip.decompress(data)
                digest = hashlib.sha256(data).hexdigest()
                if digest != net.sha256:
                    problems.append(f"{member}: sha256 {digest} differs from the pinned {net.sha256}")
                    continue
                target = net.cache_path(cache)
                target.parent.mkdir(parents=True, exist_ok=True)
                partial = target.with_suffix(".partial")
                partial.write_bytes(data)
                os.replace(partial, target)  # atomic: a reader never sees half a file
    except zipfile.BadZipFile as err:
        raise FetchError(f"{wheel.name}: not a zip file ({err})") from None
    if problems:
        raise FetchError(f"{wheel.name}: " + "; ".join(problems))


def load_real_net(name: str, cache_dir: str | os.PathLike[str] | None = None) -> World:
    """The registered network ``name`` as a World, with its map id and attribution (fetched on first use)."""
    net = real_net(name)
    return load_sumo_net(fetch_real_net(name, cache_dir), map_id=net.map_id, attribution=net.attribution)


def fetch_berlin_net(cache_dir: str | os.PathLike[str] | None = None, *, timeout_s: float = 900.0) -> Path:
    """Path of the south-east Berlin network (5.4 MB), ``<cache>/eclipse-sumo-1.28.0/DRT/osm.net.xml``.

    :func:`fetch_real_net` ``("berlin")``: on first use the wheel is downloaded once and every
    registered network is extracted with it.
    """
    return fetch_real_net("berlin", cache_dir, timeout_s=timeout_s)


def load_berlin(cache_dir: str | os.PathLike[str] | None = None) -> World:
    """The ``berlin-se`` world (fetched on first use, see :func:`fetch_berlin_net`)."""
    return load_real_net("berlin", cache_dir)
