"""Progress bars that can be switched off (CI, logs) without changing the loops that use them."""

from __future__ import annotations

from tqdm import tqdm

__all__ = ["bar"]


def bar(*, total: int, desc: str, enabled: bool = True, unit: str = "frame") -> tqdm:
    """A ``tqdm`` bar on stderr; a disabled one still accepts ``update`` and ``set_postfix``."""
    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, dynamic_ncols=True, leave=False)
