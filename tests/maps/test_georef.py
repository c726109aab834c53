"""A world's georeference: kept through world.json, taken from a SUMO net's <location>, and lon/lat out of it."""

from __future__ import annotations

import numpy as np
import pytest

from nmp.maps.world import GeoReference, World

UTM33 = "+proj=utm +zone=33 +ellps=WGS84 +datum=WGS84 +units=m +no_defs"


def test_map_points_to_wgs84() -> None:
    # UTM zone 33's central meridian is 15° E (easting 500 000 m); 1 km north is about 0.009° of latitude.
    ref = GeoReference(UTM33, (500000.0, 5800000.0))
    (lon0, lat0), (lon1, lat1) = ref.to_lonlat(np.array([[0.0, 0.0], [0.0, 1000.0]]))
    assert lon0 == pytest.approx(15.0, abs=1e-9) and lon1 == pytest.approx(15.0, abs=1e-9)
    assert 52.0 < lat0 < 52.6 and lat1 - lat0 == pytest.approx(0.009, abs=0.0005)


def test_the_georeference_survives_world_json_and_worlds_without_one_stay_as_they_were(tmp_path) -> None:
    world = World("w", georef=GeoReference(UTM33, (1.5, -2.0)))
    world.save(tmp_path / "a.json")
    assert World.load(tmp_path / "a.json").georef == world.georef
    World("w").save(tmp_path / "b.json")
    assert "georef" not in (tmp_path / "b.json").read_text()
    assert World.load(tmp_path / "b.json").georef is None


def test_a_sumo_import_keeps_netconverts_projection(tmp_path) -> None:
    from nmp.sim.sumo import load_sumo_net
    from tests.sim.test_sumo import NET

    path = tmp_path / "t.net.xml"
    path.write_text(NET)
    world = load_sumo_net(path)
    assert world.georef is not None and world.georef.proj.startswith("+proj=utm +zone=33")
    assert world.georef.origin_m == (390000.0, 5800000.0)  # -netOffset: map (0, 0) is UTM (390 000, 5 800 000)
    lon, lat = world.georef.to_lonlat(np.zeros((1, 2)))[0]
    assert 13.3 < lon < 13.5 and 52.2 < lat < 52.5  # origBoundary="13.4,52.4,13.5,52.5"
