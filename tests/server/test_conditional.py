"""ETag parsing and RFC 9110 precondition evaluation, without HTTP."""

from __future__ import annotations

import pytest

from nmp.server.conditional import (
    EntityTag,
    Preconditions,
    coded_etag,
    make_etag,
    parse_etags,
    strong_match,
    weak_match,
)
from nmp.server.errors import InvalidPrecondition, PreconditionFailed, PreconditionRequired

CURRENT = make_etag(3, "ab" * 32)


def test_etag_format_is_a_quoted_strong_tag() -> None:
    assert CURRENT == '"3-abababababababab"'
    assert coded_etag(CURRENT, "zstd") == '"3-abababababababab-zstd"'
    assert coded_etag(CURRENT, None) == coded_etag(CURRENT, "identity") == CURRENT


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("*", "*"),
        (" * ", "*"),
        ('"a"', (EntityTag("a"),)),
        ('W/"a", "b"', (EntityTag("a", weak=True), EntityTag("b"))),
        (' "a" ,, "b" ', (EntityTag("a"), EntityTag("b"))),
        ('""', (EntityTag(""),)),
    ],
)
def test_parse(value: str, expected: object) -> None:
    assert parse_etags(value) == expected


@pytest.mark.parametrize("value", ["a", '"a', 'a"', '"a" "b"', 'w/"a"', "", " , ", '"a", *', '"a b"'])
def test_parse_rejects_malformed(value: str) -> None:
    with pytest.raises(InvalidPrecondition):
        parse_etags(value)


def test_comparisons() -> None:
    opaque = CURRENT[1:-1]
    assert strong_match(EntityTag(opaque), CURRENT)
    assert strong_match(EntityTag(opaque + "-zstd"), CURRENT)  # the coded representation of this version
    assert not strong_match(EntityTag(opaque, weak=True), CURRENT)
    assert weak_match(EntityTag(opaque, weak=True), CURRENT)
    assert not weak_match(EntityTag("3-other"), CURRENT)


def test_write_preconditions() -> None:
    with pytest.raises(PreconditionRequired):
        Preconditions.parse(None, None).check_write(CURRENT)
    Preconditions.parse(CURRENT, None).check_write(CURRENT)
    Preconditions.parse("*", None).check_write(CURRENT)
    Preconditions.parse(None, True).check_write(None)
    Preconditions.parse(None, '"other"').check_write(CURRENT)  # If-None-Match with a list
    for if_match, if_none_match, current in [
        ('"other"', None, CURRENT),
        ("*", None, None),
        (CURRENT, None, None),
        (None, "*", CURRENT),
        (None, f"W/{CURRENT}", CURRENT),
        (CURRENT, "*", CURRENT),  # both: If-Match holds, If-None-Match fails
    ]:
        with pytest.raises(PreconditionFailed) as info:
            Preconditions.parse(if_match, if_none_match).check_write(current)
        assert info.value.current_etag == current


def test_read_preconditions() -> None:
    assert Preconditions.parse(None, None).check_read(CURRENT) == 200
    assert Preconditions.parse(None, CURRENT).check_read(CURRENT) == 304
    assert Preconditions.parse(None, "*").check_read(CURRENT) == 304
    assert Preconditions.parse(None, "*").check_read(None) == 200
    assert Preconditions.parse('"x"', CURRENT).check_read(CURRENT) == 412  # If-Match is evaluated first
    assert Preconditions.parse(CURRENT, '"x"').check_read(CURRENT) == 200
