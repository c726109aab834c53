"""Observation ids: which of a vehicle's observations a tile write contains (exactly-once bookkeeping).

An *observation* is one frame of one vehicle run, fused into every tile its footprint touched.
Its id is ``(run, seq)``: ``run`` is an id the vehicle picks at start (random, so a restarted
vehicle with the same writer id never reuses one), ``seq`` counts the run's frames from 1.  A tile
write says which of the run's observations its bytes add on top of the version it replaces; the
server records that in the commit, so the log of each tile shows every observation applied to it
— and a client whose write answer was lost can look its observations up instead of applying them
again (docs/client.md).

Text form, on the wire (``X-NMP-Observations`` header, batch item ``observations``), in the
commit log and in the SQLite column::

    <run>:<ranges>        e.g.  "3f9a0c2be4d1:1-5,7,9-12"

``run`` is 1–64 characters of ``[A-Za-z0-9._-]``; ``ranges`` is a comma-separated list of ``N`` or
``N-M`` (``N <= M``, integers ``0 … 2^63-1``).  :meth:`ObservationIds.parse` accepts any order and
overlap and :class:`ObservationIds` prints the canonical form (ascending, merged).  Ranges are
kept as ranges: a text of a few bytes may name 2^63 observations, so nothing here expands them.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

__all__ = ["MAX_OBSERVATIONS_TEXT", "RUN_PATTERN", "ObservationIds", "canonical_observations", "overlap_counts"]

RUN_PATTERN = r"^[A-Za-z0-9._-]{1,64}$"
MAX_OBSERVATIONS_TEXT = 4096  # characters; a tile's pending observations are a few contiguous runs
_MAX_SEQ = (1 << 63) - 1
_RUN = re.compile(r"[A-Za-z0-9._-]{1,64}")  # RUN_PATTERN, for fullmatch (``$`` would admit a final newline)
_RANGE = re.compile(r"([0-9]{1,19})(?:-([0-9]{1,19}))?")  # ASCII digits only: \d admits other scripts' digits

Range = tuple[int, int]  # inclusive (lo, hi)


def _merge(ranges: Iterable[Range]) -> tuple[Range, ...]:
    """Sorted, disjoint, non-adjacent ranges covering the same seqs."""
    out: list[list[int]] = []
    for lo, hi in sorted(ranges):
        if out and lo <= out[-1][1] + 1:
            out[-1][1] = max(out[-1][1], hi)
        else:
            out.append([lo, hi])
    return tuple((lo, hi) for lo, hi in out)


@dataclass(frozen=True)
class ObservationIds:
    """A set of one run's observation seqs, as merged inclusive ranges."""

    run: str
    ranges: tuple[Range, ...]

    def __post_init__(self) -> None:
        if not _RUN.fullmatch(self.run):
            raise ValueError(f"observation run must be 1 to 64 of [A-Za-z0-9._-], got {self.run!r}")
        if any(not 0 <= lo <= hi <= _MAX_SEQ for lo, hi in self.ranges):
            raise ValueError(f"observation seqs must be 0 … 2^63-1 with lo <= hi, got {self.ranges!r}")
        object.__setattr__(self, "ranges", _merge(self.ranges))

    @classmethod
    def of(cls, run: str, seqs: Iterable[int]) -> ObservationIds:
        return cls(run, tuple((s, s) for s in seqs))

    @classmethod
    def parse(cls, text: str) -> ObservationIds:
        """``"<run>:<ranges>"`` → ids; :class:`ValueError` saying what is wrong otherwise."""
        if len(text) > MAX_OBSERVATIONS_TEXT:
            raise ValueError(f"observation ids must be at most {MAX_OBSERVATIONS_TEXT} characters, got {len(text)}")
        run, sep, rest = text.partition(":")
        if not sep or not rest:
            raise ValueError(f"observation ids must look like '<run>:<ranges>', e.g. 'a1b2:1-5,7', got {text!r}")
        ranges = []
        for part in rest.split(","):
            m = _RANGE.fullmatch(part)
            if m is None:
                raise ValueError(f"observation range must be N or N-M, got {part!r} in {text!r}")
            lo = int(m.group(1))
            ranges.append((lo, lo if m.group(2) is None else int(m.group(2))))
        return cls(run, tuple(ranges))

    def __str__(self) -> str:
        return f"{self.run}:" + ",".join(str(lo) if lo == hi else f"{lo}-{hi}" for lo, hi in self.ranges)

    @property
    def count(self) -> int:
        """How many seqs (not ``len()``: it may exceed what ``len`` can return)."""
        return sum(hi - lo + 1 for lo, hi in self.ranges)

    def __contains__(self, seq: object) -> bool:
        return isinstance(seq, int) and any(lo <= seq <= hi for lo, hi in self.ranges)

    def __iter__(self) -> Iterator[int]:
        """Every seq, ascending (only for sets this process made itself: ranges may be huge)."""
        for lo, hi in self.ranges:
            yield from range(lo, hi + 1)


def canonical_observations(text: str) -> str:
    """The canonical text of ``text`` (pydantic validator and header parser); ValueError if malformed."""
    return str(ObservationIds.parse(text))


def overlap_counts(covering: Iterable[Range], wanted: Iterable[Range]) -> tuple[int, int]:
    """``(seqs covered more than once by covering, seqs of wanted covered by none)`` — by a sweep, not expansion.

    ``covering`` are the ranges of several commits of one tile and run (overlaps are what the audit
    looks for); ``wanted`` are the seqs the vehicle saw committed to that tile.
    """
    events: dict[int, int] = {}
    for lo, hi in covering:
        events[lo] = events.get(lo, 0) + 1
        events[hi + 1] = events.get(hi + 1, 0) - 1
    multiple = 0
    covered: list[Range] = []
    depth, start = 0, 0
    for point in sorted(events):
        if depth >= 2:
            multiple += point - start
        if depth >= 1:
            covered.append((start, point - 1))
        depth, start = depth + events[point], point
    union = _merge(covered)
    missing = 0
    for lo, hi in _merge(wanted):
        inside = sum(max(0, min(hi, b) - max(lo, a) + 1) for a, b in union)
        missing += hi - lo + 1 - inside
    return multiple, missing
