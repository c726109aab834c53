"""Entity tags and conditional requests, after RFC 9110 §8.8.3 and §13.

Our ETags are strong and opaque: ``"<version>-<sha256 prefix>"``, where ``version`` counts the
tile's writes (so a rewrite of identical bytes still gets a new tag).  A response whose content
is zstd-coded is a different representation, so it carries a distinct strong tag (§8.8.3:
"a strong entity tag for a content-encoded representation has to be distinct"): the identity tag
with ``-zstd`` appended inside the quotes.  Both representations are current for the same tile
version, so in preconditions the server accepts either tag for that version.

Evaluation order is §13.2.2: ``If-Match`` first, then ``If-None-Match``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from nmp.server.errors import InvalidPrecondition, PreconditionFailed, PreconditionRequired

ZSTD_SUFFIX = "-zstd"
_ENTITY_TAG = re.compile(r'\s*(W/)?"([\x21\x23-\x7e\x80-\xff]*)"\s*(?:,|$)')

Star = Literal["*"]


def make_etag(version: int, sha256_hex: str) -> str:
    """The strong ETag of a tile version (identity content coding)."""
    return f'"{version}-{sha256_hex[:16]}"'


def coded_etag(etag: str, coding: str | None) -> str:
    """The ETag of the same version sent with content coding ``coding`` (None or 'identity': unchanged)."""
    if coding in (None, "identity"):
        return etag
    return f'{etag[:-1]}-{coding}"'


@dataclass(frozen=True)
class EntityTag:
    opaque: str
    weak: bool = False

    @property
    def version_tag(self) -> str:
        """The opaque tag with any content-coding suffix removed: names the tile version."""
        return self.opaque.removesuffix(ZSTD_SUFFIX)


def parse_etags(value: str, header: str = "If-Match") -> Star | tuple[EntityTag, ...]:
    """Parse an ``If-Match`` / ``If-None-Match`` field value: ``*`` or a list of entity tags."""
    text = value.strip()
    if text == "*":
        return "*"
    tags: list[EntityTag] = []
    pos = 0
    while pos < len(text):
        if text[pos] in ", \t":  # empty list elements are allowed (RFC 9110 §5.6.1)
            pos += 1
            continue
        m = _ENTITY_TAG.match(text, pos)
        if m is None:
            raise InvalidPrecondition(
                f"{header} must be '*' or a list of quoted entity tags like \"3-a1b2c3\", got {value!r}"
            )
        tags.append(EntityTag(m.group(2), weak=m.group(1) is not None))
        pos = m.end()
    if not tags:
        raise InvalidPrecondition(f"{header} is empty")
    return tuple(tags)


def strong_match(tag: EntityTag, current: str) -> bool:
    """RFC 9110 §8.8.3.2 strong comparison against our (always strong) current ETag."""
    return not tag.weak and tag.version_tag == _opaque(current)


def weak_match(tag: EntityTag, current: str) -> bool:
    """RFC 9110 §8.8.3.2 weak comparison: the weakness indicator is ignored."""
    return tag.version_tag == _opaque(current)


def _opaque(etag: str) -> str:
    return etag[1:-1].removesuffix(ZSTD_SUFFIX)


@dataclass(frozen=True)
class Preconditions:
    """The parsed ``If-Match`` / ``If-None-Match`` of one request (``None`` = header absent)."""

    if_match: Star | tuple[EntityTag, ...] | None = None
    if_none_match: Star | tuple[EntityTag, ...] | None = None

    @classmethod
    def parse(cls, if_match: str | None, if_none_match: str | bool | None) -> Preconditions:
        """From raw field values; ``if_none_match=True`` is shorthand for ``*`` (create only)."""
        if if_none_match is True:
            if_none_match = "*"
        elif if_none_match is False:
            if_none_match = None
        return cls(
            None if if_match is None else parse_etags(if_match, "If-Match"),
            None if if_none_match is None else parse_etags(if_none_match, "If-None-Match"),
        )

    @property
    def present(self) -> bool:
        return self.if_match is not None or self.if_none_match is not None

    def _if_match_holds(self, current: str | None) -> bool:
        if self.if_match is None:
            return True
        if self.if_match == "*":
            return current is not None
        return current is not None and any(strong_match(t, current) for t in self.if_match)

    def _if_none_match_holds(self, current: str | None) -> bool:
        if self.if_none_match is None:
            return True
        if self.if_none_match == "*":
            return current is None
        return current is None or not any(weak_match(t, current) for t in self.if_none_match)

    def check_write(self, current: str | None) -> None:
        """For a state-changing request: raise 428 without conditions, 412 when they do not hold."""
        if not self.present:
            raise PreconditionRequired()
        if not self._if_match_holds(current):
            raise PreconditionFailed(current)
        if not self._if_none_match_holds(current):
            raise PreconditionFailed(
                current,
                f"the tile already exists at version {current} (If-None-Match: {self._describe_none_match()})",
            )

    def check_read(self, current: str | None) -> Literal[200, 304, 412]:
        """For GET/HEAD: 412 if If-Match fails, 304 if If-None-Match fails, else 200."""
        if not self._if_match_holds(current):
            return 412
        if not self._if_none_match_holds(current):
            return 304
        return 200

    def _describe_none_match(self) -> str:
        if self.if_none_match == "*" or self.if_none_match is None:
            return "*"
        return ", ".join(("W/" if t.weak else "") + f'"{t.opaque}"' for t in self.if_none_match)
