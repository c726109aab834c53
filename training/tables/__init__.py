"""The paper's tables, one module each, registered by name with ``@register_table`` (as timm's ``register_model``).

A table is a :class:`Table` subclass in ``training/tables/<name>.py``.  Its class is its recipe: ``rows`` asks the
pipeline (:class:`training.pipeline.Pipeline`) for the evaluation steps the table is made of — which runs, seeds,
variants and datasets — and assembles its rows from them; ``evaluate`` is its own evaluation of a step's models,
for a table that has one.  ``markdown`` and ``plots`` are its reporting: the ``results.md`` page with its targets
(met or missed, with the numbers) or findings, and its PNGs; the helpers they call are the module's functions.

``nmp-train paper`` / ``status``, ``make paper`` and the Makefile's ``paper-%`` enumerate :func:`names`.  The table
digest (training/sources.py) covers this registry and every table's class less ``markdown`` and ``plots``: a table
whose steps change is made again from the steps there are; its page follows the report code on every run.  So
whatever ``rows`` calls lives in the class or in the pipeline, never at module level.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

if TYPE_CHECKING:
    from nmp.training.config import ExperimentConfig
    from nmp.training.pipeline import Pipeline

__all__ = ["Table", "check_variants", "get", "names", "register_table"]


class Table:
    """One paper table: its steps and rows (the recipe), its page, targets and plots (the report)."""

    name: ClassVar[str]
    order: ClassVar[int]
    """``make paper`` makes the tables in this order: the tables that choose a default first (resolution, fusion,
    epochs, change training: each decides what every later table trains), then Table 1 and what its runs already
    give, the other variants' own training last, so that an interrupted run has the cheap tables committed."""
    variants: ClassVar[str | None] = None
    """What its ``[[paper.variants]]`` vary (None: it takes none)."""
    first_seed_only: ClassVar[bool] = False
    """Whether its steps are the first stage-2 seed's alone; its record's ``seeds`` then names that seed only."""

    def rows(self, pipeline: Pipeline) -> dict[str, Any]:
        """The table's results from its evaluation steps (``pipeline.missing`` names those still to run)."""
        raise NotImplementedError

    def evaluate(self, models, dataset, cache, refs, scored, *, threshold: float, progress: bool, desc: str) -> Any:
        """The table's own evaluation of one step's models (``Pipeline.evaluate_more``), for a table that has one."""
        raise NotImplementedError(f"{self.name} has no evaluation of its own")

    def markdown(self, record: dict[str, Any]) -> tuple[str, list[str]]:
        """``results.md`` of the table's record, and its target or finding lines."""
        raise NotImplementedError

    def plots(self, record: dict[str, Any], folder: Path) -> list[Path]:
        """The table's PNGs in ``folder``."""
        raise NotImplementedError


_TABLES: dict[str, Table] = {}
T = TypeVar("T", bound=type[Table])


def register_table(cls: T) -> T:
    """Class decorator: one instance of ``cls`` under ``cls.name``."""
    if cls.name in _TABLES:
        raise ValueError(f"table {cls.name!r} is registered twice")
    _TABLES[cls.name] = cls()
    return cls


def names() -> tuple[str, ...]:
    """Every table's name, in the order ``make paper`` makes them."""
    return tuple(sorted(_TABLES, key=lambda name: _TABLES[name].order))


def get(name: str) -> Table:
    try:
        return _TABLES[name]
    except KeyError:
        raise KeyError(f"unknown table {name!r}; have {list(names())}") from None


def check_variants(config: ExperimentConfig) -> None:
    """Every ``[[paper.variants]]`` names a table that takes variants (before anything trains)."""
    from nmp.training.config import ConfigError

    takes = {name: t.variants for name, t in _TABLES.items() if t.variants}
    for v in config.paper.variants:
        if v.table not in takes:
            have = ", ".join(f"{name} ({what})" for name, what in takes.items())
            raise ConfigError(f"variant {v.name!r}: table {v.table!r} takes no variants; those that do: {have}")


# The tables register themselves as they are imported.
from nmp.training.tables import change, epochs, table1, table2, table3, table4, table6, table7, table8  # noqa: E402, F401
