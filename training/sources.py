"""Which sources made a number, a trained run or a dataset: digests that say when to redo it.

Four digests, each over the Python files that can change what it stamps (paths and contents, sorted):

* :func:`code_digest` — every evaluation step and table: the packages that produce the numbers, less reporting,
  the CLIs and the orchestration, plus the ``contract`` modules they import.
* :func:`training_digest` — a trained run: what ``training.stage1`` and ``training.stage2`` import, followed
  through the project's packages.  An evaluation or report change leaves the runs current; a model change does not.
* :func:`dataset_digest` — a rendered dataset: what ``sim.dataset`` and the world loaders import.
* :func:`recipe_digest` — with :func:`code_digest`, every table: the orchestration that names a table's steps
  (which seeds, variants, datasets), read as syntax, so a table that gains a step is made again (its finished steps
  are reused) and a comment makes nothing again.

A paper table is a module of the registry ``training/tables/`` and holds both its recipe and its report.  The
split follows what each part can change.  No table module is in :func:`code_digest`: a step's numbers do not depend
on which table asks for it, and the steps' keys name what they were made from.  The recipe is
``training/pipeline.py`` (how steps are trained, evaluated and cached), the registry (``tables/__init__.py``) and
each table's class less its reporting methods (``markdown``, ``plots``), read as its syntax tree so that a comment
changes nothing.  The rest of a table's module — its page, targets and plots, and the helpers they call — is
reporting, like ``training/report.py``: a current table is told again from its record on every run, so a wording
change rewrites ``results.md`` without making the table again.  ``training/release.py`` copies checkpoints and
writes their model card; it makes no number, so it is in neither digest.
"""

from __future__ import annotations

import ast
import hashlib
from collections.abc import Iterable
from functools import lru_cache
from pathlib import Path

__all__ = [
    "ROOT",
    "code_digest",
    "dataset_digest",
    "digested_sources",
    "imported_sources",
    "recipe_digest",
    "training_digest",
]

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("contract", "maps", "model", "sim", "evaluation", "training")

# The sources a table's numbers depend on: these packages, less reporting, the CLIs, the release and the orchestration
# (what it passes to the steps — seeds, levels, settings — is in every step's key), plus the modules of the shared
# contract that they import: geometry, the scene format, and the wire format (Table 7 measures the bytes of tiles and
# deltas). The REST module is not imported, so service work does not invalidate the committed results.
CODE = ("maps", "model", "sim", "evaluation", "training")
# The config module is left out as it is from the training digest: what its values make (the runs' settings, the
# data's spec, the evaluation settings) is in every step's key, so a new field with a default stales no step.
_NOT_CODE = {
    "training/config.py",
    "training/report.py",
    "training/cli.py",
    "training/eval_cli.py",
    "training/pipeline.py",
    "training/release.py",
    "training/sources.py",
}
_TABLES = "training/tables"  # the paper tables: recipe and report, none of it in the numbers' digest

# What a run is trained by.  The config module's values are in each run's settings themselves, so a new field with a
# default does not retrain anything.
_TRAINING = ("training/stage1.py", "training/stage2.py")
_NOT_TRAINING = {"training/config.py", "training/sources.py"}  # this module names the sources; it trains nothing
_DATASET = ("sim/dataset.py", "sim/cli.py")
_RECIPE = ("training/pipeline.py", f"{_TABLES}/__init__.py")
_REPORTING = frozenset({"markdown", "plots"})  # a table's methods that tell its record, in no digest


def _module(name: str, root: Path) -> Path | None:
    path = root / (name.replace(".", "/") + ".py")
    if path.is_file():
        return path
    package = root / name.replace(".", "/") / "__init__.py"
    return package if package.is_file() else None


def imported_sources(start: Iterable[Path], root: Path = ROOT, packages: Iterable[str] = PACKAGES) -> set[Path]:
    """``start`` and the modules of ``packages`` they import, followed transitively (absolute imports only)."""
    packages = tuple(packages)
    found = set(start)
    todo = list(found)
    while todo:
        tree = ast.parse(todo.pop().read_text())
        for node in ast.walk(tree):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]  # a name may be a module
            for name in names:
                if not name.startswith("nmp."):
                    continue
                parts = name.split(".")[1:]  # nmp.<folder>.<module>: the folder at the top of the repository
                if parts[0] not in packages:
                    continue
                # `import a.b.c` runs a/__init__.py and a/b/__init__.py too
                for depth in range(1, len(parts) + 1):
                    module = _module(".".join(parts[:depth]), root)
                    if module is not None and module not in found:
                        found.add(module)
                        todo.append(module)
    return found


def _digest(paths: Iterable[Path], root: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(set(paths)):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def digested_sources(root: Path = ROOT) -> list[Path]:
    """The Python files whose contents :func:`code_digest` covers, sorted."""
    paths = [
        path
        for pkg in CODE
        for path in (root / pkg).rglob("*.py")
        if path.relative_to(root).as_posix() not in _NOT_CODE and not path.is_relative_to(root / _TABLES)
    ]
    return sorted(imported_sources(paths, root, packages=("contract",)) | {root / "contract" / "__init__.py"})


def code_digest(root: Path = ROOT) -> str:
    """SHA-256 over the Python sources that produce the numbers (paths and contents, sorted)."""
    return _digest(digested_sources(root), root)


def training_sources(root: Path = ROOT) -> list[Path]:
    """The Python files a trained run depends on, sorted (see :func:`training_digest`)."""
    start = [root / p for p in _TRAINING if (root / p).is_file()]
    return sorted(p for p in imported_sources(start, root) if p.relative_to(root).as_posix() not in _NOT_TRAINING)


@lru_cache  # the sources do not change under a running process; every settings dict asks
def training_digest(root: Path = ROOT) -> str:
    """A digest of the code that trains: part of every run's settings, so a model change retrains."""
    return _digest(training_sources(root), root)


@lru_cache
def dataset_digest(root: Path = ROOT) -> str:
    """A digest of the code that renders a dataset: stamped beside it, so a renderer change renders it again."""
    start = [root / p for p in _DATASET if (root / p).is_file()]
    return _digest(imported_sources(start, root), root)


def _table_recipe(path: Path) -> str:
    """A table module's classes less their reporting methods, as syntax (comments and layout do not count)."""
    classes = []
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.ClassDef):
            node.body = [n for n in node.body if not (isinstance(n, ast.FunctionDef) and n.name in _REPORTING)] or [
                ast.Pass()
            ]
            classes.append(ast.unparse(node))
    return "\n".join(classes)


@lru_cache
def recipe_digest(root: Path = ROOT) -> str:
    """A digest of the orchestration that decides which evaluation steps make up each table: the pipeline, the
    registry and each table's class less its reporting methods, all as syntax (a comment re-makes no table)."""
    h = hashlib.sha256()
    for p in _RECIPE:
        h.update(p.encode() + b"\0" + ast.unparse(ast.parse((root / p).read_text())).encode() + b"\0")
    for path in sorted((root / _TABLES).glob("*.py")):
        if path.name != "__init__.py":
            h.update(path.relative_to(root).as_posix().encode() + b"\0" + _table_recipe(path).encode() + b"\0")
    return h.hexdigest()[:16]
