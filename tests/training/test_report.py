"""The targets the tables' pages print, told from a record."""

from __future__ import annotations

import pytest

from nmp.sim.procedural import generate_city
from nmp.sim.sumo import REAL_NETS
from nmp.training.report import no_prior_met
from nmp.training.tables.table4 import inter_target


@pytest.mark.parametrize(
    ("gaps", "met"),
    [
        ([0.0, 0.0, 0.0], True),
        ([-0.1, -0.3, 0.0], True),  # mean −0.13, worst seed −0.3
        ([-0.3, -0.3, -0.3], False),  # every seed within 0.5, the mean not within 0.2
        ([0.3, 0.3, -0.6], False),  # the mean is 0, one seed is 0.6 below
        ([-0.2], True),
        ([], False),  # no seed made: nothing is met
    ],
)
def test_the_no_prior_target_is_the_mean_within_0_2_and_every_seed_within_0_5(gaps: list[float], met: bool) -> None:
    assert no_prior_met(gaps) is met


def test_earlier_drives_must_add_4_on_procedural_cities_and_3_on_real_roads() -> None:
    for layout in ("grid", "irregular"):  # the map ids the procedural worlds are written with
        assert inter_target(generate_city(1, layout=layout, blocks=(2, 2)).map_id) == 4.0
    assert REAL_NETS and all(inter_target(net.map_id) == 3.0 for net in REAL_NETS.values())
