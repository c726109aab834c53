"""Progress for long loops: a ``tqdm`` bar on a terminal, or plain log lines (CI, ``--no-progress``, files)."""

from __future__ import annotations

import logging
import time
from typing import Any

from tqdm import tqdm

__all__ = ["bar"]

log = logging.getLogger("nmp.progress")


class _LogLines:
    """The part of ``tqdm``'s interface the loops use; logs a line every ``every`` of the total (and at the end)."""

    def __init__(self, total: int, desc: str, unit: str, every: float = 0.1) -> None:
        self.total, self.desc, self.unit = total, desc, unit
        self.n, self._next = 0, every * total
        self._every = every * total
        self._t0 = time.perf_counter()
        self._postfix = ""

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.n >= self._next or self.n >= self.total:
            self._next = self.n + self._every
            seconds = time.perf_counter() - self._t0
            rate = self.n / seconds if seconds > 0 else 0.0
            log.info(
                "%s: %d/%d %ss (%.0f%%, %.1f/s)%s",
                self.desc,
                self.n,
                self.total,
                self.unit,
                100 * self.n / max(self.total, 1),
                rate,
                self._postfix,
            )

    def set_postfix(self, **values: Any) -> None:
        self._postfix = " " + " ".join(f"{k}={v}" for k, v in values.items())

    def close(self) -> None:
        return None

    def __enter__(self) -> _LogLines:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


def bar(*, total: int, desc: str, enabled: bool = True, unit: str = "frame") -> tqdm | _LogLines:
    """A ``tqdm`` bar on stderr; disabled, progress is logged (``nmp.progress``) every tenth of the way."""
    if not enabled:
        return _LogLines(total, desc, unit)
    return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, leave=False)
