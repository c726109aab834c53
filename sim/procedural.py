"""Seeded procedural cities: a street grid (regular, or perturbed with missing and curved streets).

Every street is two-way with 1–4 lanes per direction (one count per street line, so an arterial
keeps its width across the city), lanes 3.2–3.5 m wide.  Paint follows a European city:

* a **solid** centre line between the two directions, **dashed** lines between lanes of one direction;
* dividers stop ``stop_gap_m`` before a crossing (or before the junction where there is none);
* a **crossing** (zebra area, 3–4 m deep, spanning the carriageway) on each arm of every
  junction where three or more streets meet, just outside the junction area;
* **boundaries** are the curbs: the rings of the unioned road surface (streets buffered to their
  width with flat ends, plus each junction's area: the convex hull of its arms' cross-sections).

The road graph has one :class:`~sim.world.RoadEdge` per street and direction from node to node,
its centreline down the middle of that direction's lanes (right-hand traffic).  The same seed
and arguments always give the same world.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from shapely.geometry import MultiPoint, Polygon

from nmp.maps.polyline import arc_lengths, cut, offset, point_at
from nmp.maps.surface import buffer_polyline, surface_to_world_parts
from nmp.maps.world import Line, RoadEdge, World

__all__ = ["Layout", "generate_city"]

Layout = Literal["grid", "irregular"]
Node = tuple[int, int]

LANE_WIDTH_RANGE_M = (3.2, 3.5)
SPEED_BY_LANES_MPS = {1: 8.33, 2: 13.89, 3: 13.89}  # 30 km/h side streets, 50 km/h; 60 km/h above
FAST_SPEED_MPS = 16.67
CORNER_M = 2.0  # extra length of a junction past the point where its arms' curbs meet
CROSSING_GAP_M = 0.5  # between the junction area and the zebra
STOP_GAP_M = 1.0  # between a zebra (or junction) and the end of the lane paint
JITTER = 0.15  # irregular layout: junctions move up to this fraction of a block
BEND = 0.10  # irregular layout: a bent street's middle is off its chord up to this fraction of its length


@dataclass
class _Street:
    """One two-way street between grid nodes ``a`` and ``b``; ``centre`` runs from ``a`` to ``b``."""

    a: Node
    b: Node
    centre: np.ndarray  # (N, 2)
    lanes: int  # per direction
    lane_width_m: float

    @property
    def half_width_m(self) -> float:
        return self.lanes * self.lane_width_m


# ----------------------------------------------------------------------------- curves


def _quad_bezier(p0: np.ndarray, p1: np.ndarray, bend_m: float, step_m: float = 2.0) -> np.ndarray:
    """A curve from ``p0`` to ``p1`` whose middle is ``bend_m`` to the left of the chord."""
    chord = p1 - p0
    length = float(np.linalg.norm(chord))
    normal = np.array([-chord[1], chord[0]]) / length
    ctrl = (p0 + p1) / 2 + normal * 2 * bend_m  # a quadratic Bézier passes half-way to its control point
    t = np.linspace(0.0, 1.0, max(8, math.ceil(length / step_m)) + 1)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * ctrl + t**2 * p1


def _rect(centre: np.ndarray, tangent: np.ndarray, depth_m: float, half_width_m: float) -> np.ndarray:
    """A rectangle ``(4, 2)``: ``depth_m`` along ``tangent``, ``2·half_width_m`` across it."""
    normal = np.array([-tangent[1], tangent[0]])
    a, b = tangent * depth_m / 2, normal * half_width_m
    return np.array([centre - a - b, centre + a - b, centre + a + b, centre - a + b])


# ----------------------------------------------------------------------------- layout


def _street_graph(rng: np.random.Generator, blocks: tuple[int, int], layout: Layout) -> list[tuple[Node, Node]]:
    """Undirected street list over the ``(bx+1) × (by+1)`` grid nodes; ``irregular`` drops some."""
    bx, by = blocks
    edges = [((i, j), (i + 1, j)) for j in range(by + 1) for i in range(bx)]
    edges += [((i, j), (i, j + 1)) for i in range(bx + 1) for j in range(by)]
    if layout == "grid":
        return edges
    # Drop about a fifth of the streets, keeping the graph connected with no dead ends (degree >= 2).
    degree: dict[Node, int] = defaultdict(int)
    for a, b in edges:
        degree[a] += 1
        degree[b] += 1
    kept = set(edges)
    target = round(0.2 * len(edges))
    for k in rng.permutation(len(edges)):
        if len(edges) - len(kept) >= target:
            break
        a, b = edges[k]
        if degree[a] <= 2 or degree[b] <= 2:
            continue
        kept.discard(edges[k])
        if _connected(kept):
            degree[a] -= 1
            degree[b] -= 1
        else:
            kept.add(edges[k])
    return [e for e in edges if e in kept]


def _connected(edges: Iterable[tuple[Node, Node]]) -> bool:
    adj: dict[Node, list[Node]] = defaultdict(list)
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    if not adj:
        return True
    start = next(iter(adj))
    seen, stack = {start}, [start]
    while stack:
        for m in adj[stack.pop()]:
            if m not in seen:
                seen.add(m)
                stack.append(m)
    return len(seen) == len(adj)


def _node_id(n: Node) -> str:
    return f"n{n[0]}_{n[1]}"


# ----------------------------------------------------------------------------- the city


def generate_city(
    seed: int,
    *,
    layout: Layout = "grid",
    blocks: tuple[int, int] = (4, 4),
    block_size_m: float = 100.0,
    lanes_range: tuple[int, int] = (1, 4),
    map_id: str | None = None,
) -> World:
    """A procedural city of ``blocks[0] × blocks[1]`` blocks, each ``block_size_m`` square (street axis to axis).

    ``layout="irregular"`` jitters the junctions (±15 % of a block), drops about a fifth of the
    streets (never disconnecting the city or leaving a dead end) and bends about a third of them.
    ``lanes_range`` bounds the lanes per direction; the map frame has its origin at junction ``n0_0``.
    Raises ``ValueError`` for bad arguments or blocks too small for the widest streets.
    """
    if layout not in ("grid", "irregular"):
        raise ValueError(f"layout must be 'grid' or 'irregular', not {layout!r}")
    bx, by = blocks
    if bx < 1 or by < 1:
        raise ValueError(f"blocks must be at least (1, 1), not {blocks}")
    lo, hi = lanes_range
    if not 1 <= lo <= hi:
        raise ValueError(f"lanes_range must satisfy 1 <= low <= high, not {lanes_range}")
    rng = np.random.default_rng(seed)
    irregular = layout == "irregular"

    pos: dict[Node, np.ndarray] = {}
    for i in range(bx + 1):
        for j in range(by + 1):
            jitter = rng.uniform(-JITTER, JITTER, 2) * block_size_m if irregular else np.zeros(2)
            pos[(i, j)] = np.array([i * block_size_m, j * block_size_m]) + jitter
    # One lane count and lane width per street line: rows (y = const) and columns (x = const).
    row_lanes = rng.integers(lo, hi + 1, by + 1)
    col_lanes = rng.integers(lo, hi + 1, bx + 1)
    row_width = np.round(rng.uniform(*LANE_WIDTH_RANGE_M, by + 1), 2)
    col_width = np.round(rng.uniform(*LANE_WIDTH_RANGE_M, bx + 1), 2)

    streets: list[_Street] = []
    for a, b in _street_graph(rng, blocks, layout):
        horizontal = a[1] == b[1]
        lanes = int(row_lanes[a[1]] if horizontal else col_lanes[a[0]])
        width = float(row_width[a[1]] if horizontal else col_width[a[0]])
        p0, p1 = pos[a], pos[b]
        if irregular and rng.random() < 0.35:
            centre = _quad_bezier(p0, p1, rng.uniform(-BEND, BEND) * float(np.linalg.norm(p1 - p0)))
        else:
            centre = np.vstack([p0, p1])
        streets.append(_Street(a, b, centre, lanes, width))

    crossing_depth = round(float(rng.uniform(3.0, 4.0)), 2)
    # Arms at each junction: (street, leaves-from-its-start?).
    arms: dict[Node, list[tuple[_Street, bool]]] = defaultdict(list)
    for st in streets:
        arms[st.a].append((st, True))
        arms[st.b].append((st, False))
    # A bend that makes a sharp junction (arms closer than 50°) is straightened: no sliver-shaped junctions.
    for node_arms in arms.values():
        if _min_gap(node_arms) < math.radians(50):
            for st, _ in node_arms:
                st.centre = np.vstack([st.centre[0], st.centre[-1]])
    radius = {n: _junction_radius(n, a) for n, a in arms.items()}
    has_crossings = {n: len(a) >= 3 and (not irregular or rng.random() < 0.9) for n, a in arms.items()}

    pieces: list[Polygon] = []
    dividers: list[Line] = []
    crossings: list[np.ndarray] = []
    graph: list[RoadEdge] = []
    for node, node_arms in arms.items():
        pieces.extend(_junction_area(node_arms, radius[node]))

    for st in streets:
        length = float(arc_lengths(st.centre)[-1])
        r_a, r_b = radius[st.a], radius[st.b]
        zebra_a = crossing_depth + CROSSING_GAP_M if has_crossings[st.a] else 0.0
        zebra_b = crossing_depth + CROSSING_GAP_M if has_crossings[st.b] else 0.0
        s0, s1 = r_a + zebra_a + STOP_GAP_M, length - r_b - zebra_b - STOP_GAP_M
        if s1 - s0 < 10.0:
            raise ValueError(
                f"block_size_m={block_size_m} is too small for streets of {st.lanes} lanes per direction: "
                f"street {_node_id(st.a)}-{_node_id(st.b)} keeps {s1 - s0:.1f} m of lane paint"
            )
        strip = buffer_polyline(cut(st.centre, r_a, length - r_b), st.half_width_m)
        if strip is not None:
            pieces.append(strip)
        paint = cut(st.centre, s0, s1)
        dividers.append(Line(paint, dashed=False))
        for k in range(1, st.lanes):
            for side in (1.0, -1.0):
                dividers.append(Line(offset(paint, side * k * st.lane_width_m, mitre=True), dashed=True))
        # A zebra on each end at a real junction, just outside the junction area (s_edge, toward the street).
        for node, s_edge, inward in ((st.a, r_a, 1.0), (st.b, length - r_b, -1.0)):
            if has_crossings[node]:
                c, t = point_at(st.centre, s_edge + inward * (CROSSING_GAP_M + crossing_depth / 2))
                crossings.append(_rect(c, t, crossing_depth, st.half_width_m))
        speed = SPEED_BY_LANES_MPS.get(st.lanes, FAST_SPEED_MPS)
        half = st.half_width_m / 2  # middle of one direction's lanes
        graph.append(RoadEdge(_node_id(st.a), _node_id(st.b), offset(st.centre, -half, mitre=True), st.lanes, speed))
        graph.append(
            RoadEdge(_node_id(st.b), _node_id(st.a), offset(st.centre, half, mitre=True)[::-1].copy(), st.lanes, speed)
        )

    _, road_surface, boundaries = surface_to_world_parts(pieces, close_m=0.05)
    return World(
        map_id=map_id or f"city-{layout}-{seed}",
        dividers=dividers,
        crossings=crossings,
        boundaries=boundaries,
        road_surface=road_surface,
        edges=graph,
        attribution=f"procedural city (sim.procedural, layout={layout}, seed={seed})",
    )


def _arm_points(st: _Street, from_start: bool) -> np.ndarray:
    """The street's centreline leaving the junction."""
    return st.centre if from_start else st.centre[::-1]


def _sorted_arms(node_arms: list[tuple[_Street, bool]]) -> list[tuple[float, _Street, bool]]:
    """Arms with their heading (radians), counter-clockwise."""
    out = []
    for st, from_start in node_arms:
        t = point_at(_arm_points(st, from_start), 0.0)[1]
        out.append((math.atan2(t[1], t[0]), st, from_start))
    return sorted(out, key=lambda a: a[0])


def _gaps(headings: list[float]) -> list[float]:
    """Angle from each heading to the next counter-clockwise one."""
    return [(headings[(k + 1) % len(headings)] - h) % (2 * math.pi) or 2 * math.pi for k, h in enumerate(headings)]


def _min_gap(node_arms: list[tuple[_Street, bool]]) -> float:
    if len(node_arms) < 2:
        return math.pi
    return min(_gaps([h for h, _, _ in _sorted_arms(node_arms)]))


def _junction_radius(node: Node, node_arms: list[tuple[_Street, bool]]) -> float:
    """How far from the junction centre its arms' straight curbs begin.

    Two arms of half-widths ``h`` meeting at angle ``θ`` have curbs that cross ``h / tan(θ/2)``
    from the centre; past that (plus a corner allowance) each arm is a plain street.
    """
    max_half = max(st.half_width_m for st, _ in node_arms)
    theta = min(max(_min_gap(node_arms), math.radians(30)), math.radians(179))
    return max_half / math.tan(theta / 2) + CORNER_M


def _junction_area(node_arms: list[tuple[_Street, bool]], radius: float) -> list[Polygon]:
    """A junction's carriageway: the hull of its arms' cross-sections at ``radius``, plus outer corners.

    Where two neighbouring arms are more than 180° apart (the outside of a bend, the straight
    side of a T skewed by the jitter), the hull would cut the corner off; the curbs there run on
    until they meet, so that corner is added.
    """
    arms = _sorted_arms(node_arms)
    right, left, heads = [], [], []
    for _, st, from_start in arms:
        c, t = point_at(_arm_points(st, from_start), radius)
        n = np.array([-t[1], t[0]]) * st.half_width_m
        right.append(c - n)
        left.append(c + n)
        heads.append(t)
    out = []
    hull = MultiPoint(np.vstack([right, left])).convex_hull
    if isinstance(hull, Polygon):
        out.append(hull)
    gaps = _gaps([h for h, _, _ in arms])
    for k, gap in enumerate(gaps):
        m = (k + 1) % len(arms)
        if gap <= math.pi + 1e-3:
            continue
        # Left curb of arm k and right curb of arm m, followed back toward the junction until they meet.
        p, q, dp, dq = left[k], right[m], -heads[k], -heads[m]
        det = dp[0] * (-dq[1]) - dp[1] * (-dq[0])
        if abs(det) < 1e-9:
            continue  # parallel curbs: the hull already covers the straight side
        u = ((q - p)[0] * (-dq[1]) - (q - p)[1] * (-dq[0])) / det
        corner = p + u * dp
        # left[k] -> right[m] is a hull edge (no arm lies in the gap), so the triangle abuts the hull.
        patch = Polygon([left[k], corner, right[m]])
        if 0 < u < 3 * radius and patch.is_valid and patch.area > 0:
            out.append(patch)
    return out
