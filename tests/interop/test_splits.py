"""Areas by footprint overlap, the original split from the devkit's lists, and the geography (Boston) split."""

from __future__ import annotations

from nmp.contract.geometry import Pose
from nmp.interop.nuscenes.importer import weather_of
from nmp.interop.nuscenes.splits import SceneTrack, areas_of, geography_split, official_split
from nmp.maps.gt import GT_BEV


def _track(name: str, x: float, t: float, location: str = "boston-seaport") -> SceneTrack:
    """A drive east along y = 0 from ``x`` over 20 m."""
    return SceneTrack(name, location, t, tuple(Pose(x + d, 0.0, 0.0) for d in range(0, 21, 5)))


def test_areas_group_overlapping_drives_in_time_order():
    tracks = [_track("s3", 0, 30), _track("s1", 2, 10), _track("s2", 500, 20), _track("s4", 505, 5)]
    assert areas_of(tracks, GT_BEV) == {"s4": ("a000", 0), "s1": ("a001", 0), "s2": ("a000", 1), "s3": ("a001", 1)}


def test_original_split_follows_the_devkit_lists_per_city():
    tracks = [_track("scene-1", 0, 1), _track("scene-2", 0, 2), _track("scene-3", 0, 3, "singapore-onenorth")]
    lists = {"mini_train": ["scene-1", "scene-3"], "mini_val": ["scene-2"]}
    boston, onenorth = official_split(tracks, lists, "v1.0-mini", GT_BEV)
    assert (boston.location, boston.train, boston.test_prior, boston.test) == (
        "boston-seaport",
        ("scene-1",),
        (),
        ("scene-2",),
    )
    assert (onenorth.train, onenorth.test) == (("scene-3",), ())


def test_geography_split_is_disjoint_and_every_scored_scene_has_a_past():
    # Two streets 400 m apart with four drives each, and a lone drive beyond each of them.
    tracks = [_track(f"w{k}", 0, k) for k in range(4)] + [_track(f"e{k}", 400, 10 + k) for k in range(4)]
    tracks += [_track("lone-w", -400, 50), _track("lone-e", 800, 60)]
    (split,) = geography_split(tracks, GT_BEV, test_fraction=0.5)
    test = set(split.test_prior) | set(split.test)
    assert test and not test & set(split.train)
    xs = {t.name: t.points[:, 0] for t in tracks}
    west, east = sorted([set(split.train), test], key=lambda names: min(xs[s].min() for s in names))
    assert max(xs[s].max() for s in west) + 2 * 35 < min(xs[s].min() for s in east)  # the line and its margins
    assert len({"lone-w", "lone-e"} & set(split.train)) == 1  # the test side's lone drive has no past: left out
    assert not {"lone-w", "lone-e"} & test
    assert all(split.areas[s][1] > 0 for s in split.test) and all(split.areas[s][1] == 0 for s in split.test_prior)
    assert len(split.test_prior) == 1 and len(split.test) == 3


def test_weather_from_the_description():
    assert [weather_of(d) for d in ("Rain, peds", "Night, difficult lighting", "night, RAIN", "Parked cars")] == [
        "rain",
        "night",
        "night-rain",
        "clear",
    ]
