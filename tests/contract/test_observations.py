import pytest

from nmp.contract.observations import ObservationIds, canonical_observations, overlap_counts


def test_parse_and_print_are_canonical():
    ids = ObservationIds.parse("run-1.a:9,3-5,1,2,6")
    assert ids.run == "run-1.a" and ids.ranges == ((1, 6), (9, 9))
    assert str(ids) == "run-1.a:1-6,9" and ids.count == 7 and list(ids) == [1, 2, 3, 4, 5, 6, 9]
    assert 4 in ids and 7 not in ids and "4" not in ids
    assert canonical_observations("r:3,3,2-3") == "r:2-3"
    assert str(ObservationIds.of("r", [5, 1, 2])) == "r:1-2,5"


@pytest.mark.parametrize(
    "bad",
    [
        *("", "r", "r:", ":1", "r:1-", "r:-1", "r:2-1", "r:1,,2", "r:1 ", "a b:1", "r:99999999999999999999", "r:1.5"),
        *("r\n:1", "r:1\n", "r:\u0661\u0662", "r:9223372036854775808"),  # newline, Arabic-Indic digits, 2^63
    ],
)
def test_malformed_text_is_refused(bad):
    with pytest.raises(ValueError):
        ObservationIds.parse(bad)


def test_huge_ranges_are_never_expanded():
    ids = ObservationIds.parse("r:0-9223372036854775807")
    assert ids.count == 1 << 63 and (1 << 62) in ids
    assert overlap_counts([(0, 1 << 62), (0, 1 << 62)], [(5, 6)]) == ((1 << 62) + 1, 0)


def test_overlap_counts_duplicates_and_missing():
    # commits holding 1-3, 3-5 and 10: seq 3 twice; acked 1-6 and 10: 6 missing
    assert overlap_counts([(1, 3), (3, 5), (10, 10)], [(1, 6), (10, 10)]) == (1, 1)
    assert overlap_counts([(1, 3), (1, 3), (2, 2)], []) == (3, 0)  # 1, 2 and 3 more than once
    assert overlap_counts([], [(1, 2)]) == (0, 2)
