"""Fetch the south-east Berlin SUMO network (first run: ~150 MB wheel from PyPI) and measure the import (B1).

    python benchmarks/berlin_import.py [--cache DIR] [--png docs/img/berlin-se.png] [--routes N]

Prints the import time and what the world holds: road length, dividers, boundaries, crossings;
the road graph (street edges and connectors, its largest strongly connected component); and
whether the graph stays on the road: the fraction of graph centreline points (every 0.5 m) inside
the road surface, for street edges and connectors, and of the paths of random drives
(``sim.drive.random_route`` + ``route_path``).  The same is measured for the graph as it was before
connectors (street edges joined at shared SUMO junction ids, a junction crossed in a straight jump).
B1 asks for >= 30 km of road (street edges, connectors not counted) with dividers and boundaries
and >= 300 crossings; exits 1 if not met.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import shapely

from nmp.maps.world import Line, RoadEdge, World
from nmp.sim.sumo import (
    BERLIN_ATTRIBUTION,
    BERLIN_MAP_ID,
    NODE_IN,
    NODE_OUT,
    SumoNet,
    fetch_berlin_net,
    is_connector,
    net_to_world,
    parse_sumo_net,
    street_length_m,
)


def _km(lines: list[Line]) -> float:
    return sum(float(np.linalg.norm(np.diff(ln.points, axis=0), axis=1).sum()) for ln in lines) / 1000


def _sumo_id(e: RoadEdge) -> str:
    return e.start[: -len(NODE_IN)]


def junction_graph(world: World, net: SumoNet) -> World:
    """The graph before connectors: the street edges, joined where they share a SUMO junction id."""
    edges = [
        RoadEdge(
            net.edges[_sumo_id(e)].from_node or "",
            net.edges[_sumo_id(e)].to_node or "",
            e.centerline,
            e.lanes,
            e.speed_mps,
        )
        for e in world.edges
        if not is_connector(e)
    ]
    return World(map_id=world.map_id, road_surface=world.road_surface, edges=edges)


def largest_scc(edges: list[RoadEdge]) -> tuple[list[RoadEdge], int]:
    """The edges and the node count of the graph's largest strongly connected component (iterative Tarjan)."""
    succ: dict[str, list[str]] = defaultdict(list)
    for e in edges:
        succ[e.start].append(e.end)
        succ.setdefault(e.end, [])
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    comp: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    n_comp = 0
    for root in succ:
        if root in index:
            continue
        work = [(root, 0)]
        while work:
            v, i = work.pop()
            if i == 0:
                index[v] = low[v] = len(index)
                stack.append(v)
                on_stack.add(v)
            if i < len(succ[v]):
                work.append((v, i + 1))
                w = succ[v][i]
                if w not in index:
                    work.append((w, 0))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            if low[v] == index[v]:
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp[w] = n_comp
                    if w == v:
                        break
                n_comp += 1
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[v])
    members: dict[int, list[RoadEdge]] = defaultdict(list)
    for e in edges:
        if comp[e.start] == comp[e.end]:
            members[comp[e.start]].append(e)
    best = max(members, key=lambda c: len(members[c]), default=None)
    if best is None:
        return [], 1
    return members[best], sum(1 for c in comp.values() if c == best)


def _sample(points: np.ndarray, step: float = 0.5) -> np.ndarray:
    """Points every ``step`` metres along a polyline, both ends included."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, arc[-1], max(2, int(np.ceil(arc[-1] / step)) + 1))
    return np.stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])], axis=-1)


class OnRoad:
    """Which points lie on the road surface (within ``tol_m``: its polygons were simplified a little)."""

    def __init__(self, world: World, tol_m: float = 0.1) -> None:
        self.surface = shapely.union_all([shapely.Polygon(p) for p in world.road_surface])
        self.grown = self.surface.buffer(tol_m)
        shapely.prepare(self.grown)

    def inside(self, pts: np.ndarray) -> np.ndarray:
        return shapely.intersects_xy(self.grown, pts[:, 0], pts[:, 1])

    def fraction(self, polylines: list[np.ndarray]) -> tuple[float, int]:
        if not polylines:
            return float("nan"), 0
        pts = np.concatenate([_sample(p) for p in polylines])
        return float(self.inside(pts).mean()), len(pts)


def _drives(world: World, on_road: OnRoad, n: int, seed: int = 0) -> tuple[float, float, float]:
    """Over ``n`` random 300 m drives: path points on road, share of drives > 1 m off road, farthest off (m)."""
    from nmp.sim.drive import random_route, route_path

    rng = np.random.default_rng(seed)
    pts = [route_path(world, random_route(world, rng, 300.0), 0).points for _ in range(n)]
    ok = [on_road.inside(p) for p in pts]
    far = [
        float(shapely.distance(on_road.surface, shapely.points(p[~k])).max()) if not k.all() else 0.0
        for p, k in zip(pts, ok, strict=True)
    ]
    return float(np.concatenate(ok).mean()), float(np.mean(np.array(far) > 1.0)), max(far)


def _pct(x: float) -> str:
    return f"{100 * x:.2f} %"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, default=None, help="cache folder (default $NMP_CACHE or ~/.cache/nmp)")
    parser.add_argument("--png", type=Path, default=None, help="also draw the map to this PNG")
    parser.add_argument("--routes", type=int, default=200, help="random drives for the on-road check (0: skip)")
    args = parser.parse_args()

    t0 = time.perf_counter()
    path = fetch_berlin_net(args.cache)
    t1 = time.perf_counter()
    net = parse_sumo_net(path)
    t2 = time.perf_counter()
    world = net_to_world(net, map_id=BERLIN_MAP_ID, attribution=BERLIN_ATTRIBUTION)
    t3 = time.perf_counter()
    s = net.stats
    n_connectors, n_straight, n_dropped = s.connectors, s.straight_connectors, s.dropped_u_turns

    streets = [e for e in world.edges if not is_connector(e)]
    connectors = [e for e in world.edges if is_connector(e)]
    street_km = street_length_m(world) / 1000
    connector_km = sum(e.length_m for e in connectors) / 1000
    # Each street counted once: a pair of opposite edges (SUMO from/to swapped) is one street.
    ends = {(net.edges[_sumo_id(e)].from_node, net.edges[_sumo_id(e)].to_node): e.length_m for e in streets}
    one_way_km = sum(length for (a, b), length in ends.items() if (b, a) not in ends or a < b) / 1000
    dashed = [d for d in world.dividers if d.dashed]
    solid = [d for d in world.dividers if not d.dashed]
    x0, y0, x1, y1 = world.bounds()
    print(f"network      {path} ({path.stat().st_size / 1e6:.1f} MB)")
    print(f"fetch        {t1 - t0:.2f} s (0 when cached)")
    print(f"import       {t3 - t1:.2f} s  (parse {t2 - t1:.2f} s, geometry {t3 - t2:.2f} s)")
    print(f"extent       {x1 - x0:.0f} m x {y1 - y0:.0f} m")
    print(
        f"net          {s.edges} normal edges, {s.lanes} lanes ({s.non_road_lanes} not road, "
        f"{s.degenerate_lanes} degenerate), {s.repaired_polygons} junction polygons repaired, "
        f"{s.connections} connections"
    )
    print(
        f"road graph   {len(streets)} street edges, {street_km:.1f} km directed, {one_way_km:.1f} km of streets; "
        f"+ {len(connectors)} connectors, {connector_km:.1f} km; "
        f"road_length_m() {world.road_length_m() / 1000:.1f} km"
    )
    print(
        f"connectors   {n_connectors} ({n_straight} straight: no usable internal lane; "
        f"{n_dropped} U-turn-only pairs dropped where the edge has another way on)"
    )
    print(
        f"dividers     {len(world.dividers)} ({len(solid)} solid, {len(dashed)} dashed), {_km(world.dividers):.1f} km"
    )
    print(f"boundaries   {len(world.boundaries)} rings, {_km(world.boundaries):.1f} km")
    print(f"crossings    {len(world.crossings)} ({s.skipped_crossings} skipped: over no road lane, or degenerate)")
    print(f"surface      {len(world.road_surface)} hole-free polygons")

    before = junction_graph(world, net)
    all_u = net_to_world(net, map_id=BERLIN_MAP_ID, all_u_turns=True)
    for name, g in (("graph", world), ("all U-turns", all_u), ("before", before)):
        scc, n_nodes = largest_scc(g.edges)
        n_streets = sum(1 for e in scc if not is_connector(e))
        print(
            f"largest SCC  {name + ':':13s}{len(scc)} of {len(g.edges)} edges ({_pct(len(scc) / len(g.edges))}), "
            f"{n_nodes} nodes; {n_streets} of {len(streets)} street edges ({_pct(n_streets / len(streets))})"
        )

    # The old graph's junction transitions: which SUMO forbids, and how its straight jumps lie.
    allowed = {(e.start[: -len(NODE_OUT)], e.end[: -len(NODE_IN)]) for e in all_u.edges if is_connector(e)}
    out_of: dict[str, list[RoadEdge]] = defaultdict(list)
    for e in before.edges:
        out_of[e.start].append(e)
    sumo_of = {id(b): _sumo_id(e) for b, e in zip(before.edges, streets, strict=True)}
    jumps: list[np.ndarray] = []
    forbidden = 0
    for a in before.edges:
        for b in out_of[a.end]:
            if b.end == a.start:
                continue  # the U-turn, which sim.drive avoids
            jumps.append(np.stack([a.centerline[-1], b.centerline[0]]))
            forbidden += (sumo_of[id(a)], sumo_of[id(b)]) not in allowed
    gap = np.array([np.linalg.norm(j[1] - j[0]) for j in jumps])
    on_road = OnRoad(world)
    f_streets, n_s = on_road.fraction([e.centerline for e in streets])
    f_conn, n_c = on_road.fraction([e.centerline for e in connectors])
    f_jump, n_j = on_road.fraction([j for j in jumps if np.linalg.norm(j[1] - j[0]) > 1e-9])
    print("on road      fraction of graph centreline points (every 0.5 m) inside the road surface (±0.1 m):")
    print(f"             street edges {_pct(f_streets)} ({n_s} points), connectors {_pct(f_conn)} ({n_c} points)")
    print(
        f"             before: {len(jumps)} junction transitions (no U-turns) of shared junction ids, "
        f"{forbidden} not allowed by any <connection> between road lanes;"
    )
    print(
        f"             their straight jumps {_pct(f_jump)} on road ({n_j} points), "
        f"gap median {np.median(gap):.1f} m, max {gap.max():.1f} m"
    )
    if args.routes:
        t4 = time.perf_counter()
        print(f"drives       {args.routes} random 300 m drives (sim.drive random_route + route_path, lane 0):")
        for name, g in (("graph", world), ("before", before)):
            f, off, far = _drives(g, on_road, args.routes)
            print(
                f"             {name + ':':8s}path points on road {_pct(f)}, drives > 1 m off road {_pct(off)}, "
                f"farthest {far:.1f} m off"
            )
        print(f"             ({time.perf_counter() - t4:.1f} s)")
    if args.png:
        from nmp.sim.draw import draw_world

        t4 = time.perf_counter()
        out = draw_world(world, args.png)
        print(f"picture      {out} ({out.stat().st_size / 1e3:.0f} kB, {time.perf_counter() - t4:.1f} s)")
    ok = street_km >= 30 and len(world.crossings) >= 300 and world.dividers and world.boundaries
    print("B1           " + ("met" if ok else "NOT met") + " (>= 30 km of road without connectors, >= 300 crossings)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
