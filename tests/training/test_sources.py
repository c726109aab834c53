"""Which sources stamp a run and a dataset: a model change retrains, an evaluation change does not."""

from __future__ import annotations

from pathlib import Path

import pytest

from nmp.training import pipeline as pl
from nmp.training.config import DataSpec, GenerateSpec
from nmp.training.sources import dataset_digest, imported_sources, training_digest, training_sources

REPO = Path(__file__).resolve().parents[2]


def _write(root: Path, rel: str, text: str) -> None:
    (root / rel).parent.mkdir(parents=True, exist_ok=True)
    (root / rel).write_text(text)


@pytest.fixture()
def tree(tmp_path: Path) -> Path:
    _write(tmp_path, "contract/__init__.py", "")
    _write(tmp_path, "contract/geometry.py", "X = 1\n")
    _write(tmp_path, "model/__init__.py", "from nmp.model.nmp import Net\n")
    _write(tmp_path, "model/nmp.py", "import nmp.model.layers\nfrom nmp.contract.geometry import X\nclass Net: ...\n")
    _write(tmp_path, "model/layers.py", "K = 3\n")
    _write(tmp_path, "training/__init__.py", "")
    _write(tmp_path, "training/config.py", "EPOCHS = 1\n")
    stage1 = "from nmp.model import Net\nfrom nmp.training.config import EPOCHS\nimport numpy\n"
    _write(tmp_path, "training/stage1.py", stage1)
    _write(tmp_path, "training/stage2.py", "from nmp.training.stage1 import Net\n")
    _write(tmp_path, "training/evaluate.py", "from nmp.model import Net\n")
    return tmp_path


def test_imports_are_followed_through_packages_and_submodules(tree: Path) -> None:
    found = {p.relative_to(tree).as_posix() for p in imported_sources([tree / "training/stage2.py"], tree)}
    assert found == {
        "training/stage2.py",
        "training/stage1.py",
        "training/__init__.py",
        "training/config.py",
        "model/__init__.py",
        "model/nmp.py",
        "model/layers.py",  # `import model.layers` inside model/nmp.py
        "contract/__init__.py",
        "contract/geometry.py",
    }


def test_training_digest_follows_the_model_but_not_evaluation_or_config(tree: Path) -> None:
    listed = {p.relative_to(tree).as_posix() for p in training_sources(tree)}
    assert "model/layers.py" in listed and "training/config.py" not in listed and "training/evaluate.py" not in listed
    before = training_digest.__wrapped__(tree)
    _write(tree, "training/evaluate.py", "from nmp.model import Net\nMETRIC = 'iou'\n")
    _write(tree, "training/config.py", "EPOCHS = 1\nNEW_FIELD = None\n")  # its values are in the settings
    assert training_digest.__wrapped__(tree) == before
    _write(tree, "model/layers.py", "K = 5\n")
    assert training_digest.__wrapped__(tree) != before


def test_the_numbers_digest_leaves_out_the_config_module_whose_values_are_in_the_keys(tree: Path) -> None:
    """A new config field with a default (a list of validation sets) stales no step: the steps' keys hold the
    settings, the data's spec and the evaluation settings that the config module makes."""
    from nmp.training.sources import code_digest, digested_sources

    assert "training/config.py" not in {p.relative_to(tree).as_posix() for p in digested_sources(tree)}
    before = code_digest(tree)
    _write(tree, "training/config.py", "EPOCHS = 1\nVALIDATION = []\n")
    assert code_digest(tree) == before
    _write(tree, "training/evaluate.py", "from nmp.model import Net\nMETRIC = 'iou'\n")
    assert code_digest(tree) != before


def test_the_repository_training_digest_covers_the_model_and_the_renderer() -> None:
    listed = {p.relative_to(REPO).as_posix() for p in training_sources(REPO)}
    assert {"model/nmp.py", "model/fusion/convgru.py", "training/stage2.py", "training/data.py"} <= listed
    assert not listed & {"training/evaluate.py", "training/report.py", "training/pipeline.py", "evaluation/metrics.py"}
    assert "training/sources.py" not in listed  # it names the sources; a change to it retrains nothing


def test_a_dataset_is_rendered_again_when_its_spec_or_renderer_changes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:

    import nmp.sim.cli
    import nmp.sim.dataset

    renders: list[Path] = []

    def fake_render(world, out: Path, config, **kwargs) -> None:
        out.mkdir(parents=True)
        (out / "manifest.json").write_text("{}")
        renders.append(out)

    monkeypatch.setattr(nmp.sim.cli, "load_world", lambda name: name)
    monkeypatch.setattr(nmp.sim.dataset, "write_dataset", fake_render)
    data = DataSpec(path=tmp_path / "city", generate=GenerateSpec(world="procedural:0"))
    pl.ensure_data(data)
    pl.ensure_data(data)
    assert len(renders) == 1  # current: kept
    pl.ensure_data(data.model_copy(update={"generate": GenerateSpec(world="procedural:0", workers=1)}))
    assert len(renders) == 1  # how many processes render it does not change what is drawn
    pl.ensure_data(data.model_copy(update={"generate": GenerateSpec(world="procedural:1")}))
    assert len(renders) == 2
    monkeypatch.setattr(pl, "dataset_digest", lambda: "other renderer")
    pl.ensure_data(data.model_copy(update={"generate": GenerateSpec(world="procedural:1")}))
    assert len(renders) == 3
    (tmp_path / "given").mkdir()
    (tmp_path / "given" / "manifest.json").write_text("{}")
    assert pl.ensure_data(DataSpec(path=tmp_path / "given")) == tmp_path / "given"  # not ours to render: kept
    assert len(renders) == 3 and dataset_digest() == dataset_digest()


def test_a_table_is_made_again_when_its_steps_change_not_its_page(tree: Path) -> None:
    """The recipe digest covers the pipeline, the registry and each table's class less its reporting methods; no
    table module is in the numbers' digest."""
    from nmp.training.sources import code_digest, digested_sources, recipe_digest

    _write(tree, "training/pipeline.py", "STEPS = 1\n")
    _write(tree, "training/tables/__init__.py", "class Table: ...\n")
    table = (
        "TARGET = 4.0\n\n\nclass T:\n    name = 't'\n\n"
        "    def rows(self, pipeline):\n        return pipeline.evaluate(0)\n\n"
        "    def markdown(self, record):\n        return f'{TARGET}', []\n"
    )
    _write(tree, "training/tables/t.py", table)
    recipe, code = recipe_digest.__wrapped__(tree), code_digest(tree)
    assert not any("tables" in p.as_posix() for p in digested_sources(tree))
    _write(tree, "training/tables/t.py", table.replace("f'{TARGET}'", "f'target {TARGET}'").replace("4.0", "3.0"))
    _write(tree, "training/tables/t.py", "# a comment\n" + (tree / "training/tables/t.py").read_text())
    assert recipe_digest.__wrapped__(tree) == recipe and code_digest(tree) == code  # its page, targets, comments
    _write(tree, "training/tables/t.py", table.replace("evaluate(0)", "evaluate(1)"))
    assert recipe_digest.__wrapped__(tree) != recipe and code_digest(tree) == code  # a step it is made of
    _write(tree, "training/tables/t.py", table)
    _write(tree, "training/pipeline.py", "# how many steps\nSTEPS = 1  # one\n")
    assert recipe_digest.__wrapped__(tree) == recipe  # the pipeline's comments
    _write(tree, "training/pipeline.py", "STEPS = 2\n")
    assert recipe_digest.__wrapped__(tree) != recipe  # the pipeline
    _write(tree, "training/pipeline.py", "STEPS = 1\n")
    _write(tree, "training/tables/__init__.py", "class Table:\n    order = 1\n")
    assert recipe_digest.__wrapped__(tree) != recipe  # the registry


def test_the_repository_recipe_covers_every_registered_table() -> None:
    from nmp.training import tables

    assert {p.stem for p in (REPO / "training" / "tables").glob("*.py")} - {"__init__"} == set(tables.names())
