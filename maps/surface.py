"""Road-surface geometry shared by the world sources (``sim.procedural``, ``sim.sumo``).

A source builds its drivable area as one shapely geometry (lanes buffered to their width,
unioned with junction areas); :func:`surface_to_world_parts` turns it into what
:class:`sim.world.World` stores: hole-free polygons for ``road_surface`` (the World contract is
"exterior rings", so a city block, which is a hole in the road surface, must not be filled in)
and the rings of the surface as ``boundaries`` (the curbs).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon, box
from shapely.geometry.base import BaseGeometry

from nmp.maps.world import Line

__all__ = ["buffer_polyline", "polygons_of", "hole_free_parts", "surface_to_world_parts"]


def buffer_polyline(points: np.ndarray, half_width_m: float) -> Polygon | None:
    """The strip ``half_width_m`` either side of a polyline ``(N, 2)``, flat at both ends; ``None`` if degenerate."""
    if len(points) < 2 or half_width_m <= 0:
        return None
    line = LineString(points)
    if line.length <= 1e-6:
        return None
    # Mitre joins keep a lane's outline parallel at a kink; the limit stops a spike at a hairpin.
    strip = line.buffer(half_width_m, cap_style="flat", join_style="mitre", mitre_limit=2.0)
    parts = polygons_of(strip)
    if not parts:
        return None
    return parts[0] if len(parts) == 1 else max(parts, key=lambda p: p.area)


def polygons_of(geom: BaseGeometry | None) -> list[Polygon]:
    """The non-empty polygonal parts of any geometry (invalid input is repaired with ``make_valid``)."""
    if geom is None or geom.is_empty:
        return []
    if not geom.is_valid:
        geom = shapely.make_valid(geom)
    if isinstance(geom, Polygon):
        return [geom] if geom.area > 0 else []
    if isinstance(geom, MultiPolygon) or hasattr(geom, "geoms"):
        out: list[Polygon] = []
        for g in geom.geoms:
            out.extend(polygons_of(g))
        return out
    return []


def hole_free_parts(poly: Polygon) -> list[Polygon]:
    """Split a polygon with holes into polygons without holes whose union is the polygon.

    Cut with a vertical line through a hole: that hole opens onto both halves' exteriors,
    so every cut removes at least one hole and the recursion ends.  The hole nearest the
    median x is chosen so the halves stay balanced (depth ~ log2 of the number of holes).
    """
    if not poly.interiors:
        return [poly]
    xs = sorted((Polygon(r).representative_point().x, i) for i, r in enumerate(poly.interiors))
    cut_x = xs[len(xs) // 2][0]
    x0, y0, x1, y1 = poly.bounds
    out: list[Polygon] = []
    for half in (box(x0 - 1, y0 - 1, cut_x, y1 + 1), box(cut_x, y0 - 1, x1 + 1, y1 + 1)):
        for part in polygons_of(poly.intersection(half)):
            out.extend(hole_free_parts(part))
    return out


def surface_to_world_parts(
    pieces: Iterable[BaseGeometry], *, min_hole_m2: float = 2.0, simplify_m: float = 0.02, close_m: float = 0.3
) -> tuple[BaseGeometry, list[np.ndarray], list[Line]]:
    """Union road pieces into ``(surface, road_surface polygons, boundary lines)``.

    Holes smaller than ``min_hole_m2`` are slivers between abutting lanes (floating point),
    not islands, and are filled; separate pieces that small are crumbs and are dropped.
    ``close_m`` is a morphological closing that fills notches narrower than twice it.
    Boundaries are closed rings, ``(N, 2)`` with first == last.
    """
    valid = [p for g in pieces for p in polygons_of(g)]
    if not valid:
        return Polygon(), [], []
    merged = shapely.union_all(valid)
    if close_m > 0:
        # A closing fills the wedge-shaped notches where two lane strips meet at an angle.
        merged = merged.buffer(close_m, join_style="mitre").buffer(-close_m, join_style="mitre")
    cleaned: list[Polygon] = []
    for poly in polygons_of(merged.simplify(simplify_m) if simplify_m > 0 else merged):
        if poly.area < min_hole_m2:
            continue  # a crumb, not a road
        holes = [r for r in poly.interiors if Polygon(r).area >= min_hole_m2]
        cleaned.append(shapely.geometry.polygon.orient(Polygon(poly.exterior, holes)))
    surface = MultiPolygon(cleaned) if len(cleaned) > 1 else cleaned[0]
    road_surface = [
        np.asarray(part.exterior.coords, dtype=np.float64)[:-1] for poly in cleaned for part in hole_free_parts(poly)
    ]
    boundaries = [
        Line(np.asarray(ring.coords, dtype=np.float64)) for poly in cleaned for ring in (poly.exterior, *poly.interiors)
    ]
    return surface, road_surface, boundaries
