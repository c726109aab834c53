from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from nmp.contract.geometry import BevSpec, GridSpec, Pose, read_prior
from nmp.training import tables
from nmp.training.config import ConfigError, load_config
from nmp.training.data import FrameRef
from nmp.training.prior import GlobalPrior
from nmp.training.stage2 import block_dropout, lockstep, stale_prior

REPO = Path(__file__).resolve().parents[2]


def _refs(area: str, n: int) -> list[FrameRef]:
    return [FrameRef(f"{area}.json", k, area, 0, "clear", float(k)) for k in range(n)]


def test_lockstep_drives_streams_side_by_side_and_refills_slots() -> None:
    a, b, c = _refs("a", 3), _refs("b", 1), _refs("c", 2)
    steps = list(lockstep([a, b, c], width=2))
    assert [[r.area for r in s] for s in steps] == [["a", "b"], ["a", "c"], ["a", "c"]]
    assert sum(len(s) for s in steps) == 6
    # Within each stream the order is kept.
    assert [r.index for s in steps for r in s if r.area == "a"] == [0, 1, 2]


def test_block_dropout_zeroes_whole_blocks() -> None:
    x = torch.ones(2, 3, 20, 30)
    out = block_dropout(x, 0.5, 10, torch.Generator().manual_seed(0))
    blocks = out[:, 0].reshape(2, 2, 10, 3, 10).permute(0, 1, 3, 2, 4).reshape(2, 6, 100)
    assert set(blocks.mean(dim=-1).unique().tolist()) <= {0.0, 1.0}  # each block all kept or all zero
    assert 0 < out.mean() < 1
    assert torch.equal(block_dropout(x, 0.0, 10, torch.Generator()), x)


def test_stale_prior_gives_seen_blocks_another_streams_prior() -> None:
    prior = torch.arange(3, dtype=torch.float32).view(3, 1, 1, 1).expand(3, 2, 20, 30).clone() + 1  # frame i: i + 1
    current = torch.ones(3, 4, 20, 30)
    current[:, :, :, 20:] = 0  # the cameras see nothing in the last 10 columns
    out = stale_prior(prior, current, 0.5, 10, torch.Generator().manual_seed(0))
    stale = out != prior
    assert torch.equal(out[stale], prior.roll(1, dims=0)[stale])  # replaced by the other stream's prior
    blocks = stale[:, 0].view(3, 2, 10, 3, 10).any(dim=(2, 4))  # whole 10 x 10 blocks, all channels alike
    assert torch.equal(stale[:, 0].view(3, 2, 10, 3, 10).all(dim=(2, 4)), blocks) and torch.equal(
        stale[:, 0], stale[:, 1]
    )
    assert blocks[:, :, :2].any() and not blocks[:, :, 2].any()  # never where the cameras see nothing
    assert torch.equal(stale_prior(prior, current, 0.0, 10, torch.Generator()), prior)
    assert torch.equal(stale_prior(prior[:1], current[:1], 0.5, 10, torch.Generator()), prior[:1])  # no other stream


def test_global_prior_round_trip_and_reset() -> None:
    bev = BevSpec((-6.0, 6.0), (-3.0, 3.0), 0.3)
    grid = GridSpec(0.3, 16, 4)
    prior = GlobalPrior(grid, bev)
    pose = Pose(10.0, -5.0, 0.3)
    assert not prior.read("m", pose).any()  # empty prior
    feats = np.random.default_rng(0).uniform(-1, 1, (4, *bev.shape)).astype(np.float32)
    prior.write("m", pose, feats)
    back = prior.read("m", pose)
    inner = np.s_[:, 2:-2, 2:-2]  # bilinear read of a rotated write: compare away from the edges
    assert np.abs(back[inner] - feats[inner]).mean() < 0.35
    assert np.corrcoef(back[inner].ravel(), feats[inner].ravel())[0, 1] > 0.8
    assert not prior.read("other-map", pose).any()  # maps do not share tiles
    # The same geometry as the client: read_prior over the stored tiles gives the same array.
    tiles = {k: t for (m, k), t in prior._tiles.items() if m == "m"}
    np.testing.assert_array_equal(read_prior(tiles, pose, bev, grid), back)
    prior.reset()
    assert len(prior) == 0 and not prior.read("m", pose).any()


def test_the_shipped_configs_load() -> None:
    for name in ("tiny", "paper", "pilot"):
        config = load_config(REPO / "configs" / f"{name}.toml")
        assert {b.encoder for b in config.bases} == {"geometric", "lss"}


def test_config_errors_name_the_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text((REPO / "configs" / "tiny.toml").read_text().replace("[stage1]", "[stage1]\nepochz = 3"))
    with pytest.raises(ConfigError, match="stage1.epochz"):
        load_config(bad)
    bad.write_text("name = 'x'\nout_dir = 'o'\n[data]\npath = 'd'\n[[bases]]\nname = 'g'\nencoder = 'nope'\n")
    with pytest.raises(ConfigError, match="unknown encoder"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")


def test_seeds_given_on_the_command_line_are_the_config_with_those_seeds(tmp_path: Path) -> None:
    """``--seeds 0`` is the committed config with ``seeds = [0]``: the same digest as that file, so the same table."""
    from nmp.training.cli import _parser
    from nmp.training.pipeline import config_digest

    paper = REPO / "configs" / "paper.toml"
    one = tmp_path / "paper-s0.toml"
    one.write_text(paper.read_text().replace("seeds = [0, 1, 2]", "seeds = [0]"))
    assert load_config(one).paper.seeds == [0] and load_config(paper).paper.seeds == [0, 1, 2]
    assert config_digest(load_config(paper, seeds=[0])) == config_digest(load_config(one))
    assert _parser().parse_args(["paper", "--config", str(paper), "--seeds", "0", "2"]).seeds == [0, 2]
    with pytest.raises(ConfigError, match="paper.seeds"):
        load_config(paper, seeds=[])


def test_a_variants_seeds_hold_the_first_seed(tmp_path: Path) -> None:
    """A variant naming fewer seeds keeps the main's first: its first row is scored beside the main's first seed."""
    tiny = (REPO / "configs" / "tiny.toml").read_text()
    variant = 'name = "res-1.2"\ntable = "table7"'
    assert variant in tiny
    ok, bad = tmp_path / "ok.toml", tmp_path / "bad.toml"
    ok.write_text(tiny.replace(variant, variant + "\nseeds = [0]"))
    assert next(v for v in load_config(ok).paper.variants if v.name == "res-1.2").seeds == [0]
    bad.write_text(tiny.replace(variant, variant + "\nseeds = [1]"))
    with pytest.raises(ConfigError, match="must hold \\[paper\\] seeds' first"):
        load_config(bad)


def test_the_real_road_test_set_is_never_trained_on_and_dataset_names_are_unique(tmp_path: Path) -> None:
    tiny = (REPO / "configs" / "tiny.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(tiny.replace('world = "procedural:1"', 'world = "berlin"'))
    with pytest.raises(ConfigError, match="'berlin' is a test set, never trained on"):
        load_config(bad)
    bad.write_text(tiny.replace('name = "second"', 'name = "straight"'))
    with pytest.raises(ConfigError, match="dataset names must be unique"):
        load_config(bad)
    config = load_config(REPO / "configs" / "paper.toml")
    assert {d.generate.world for d in config.train_also} == {"braunschweig", "a10-motorway"}
    assert "berlin" in {d.generate.world for d in config.eval.heldout}


def test_the_capacity_control_is_the_nmp_trained_blind_on_the_same_stage1() -> None:
    from nmp.training.stage1 import stage1_settings

    config = load_config(REPO / "configs" / "tiny.toml")
    control = config.capacity_control()
    assert control.stage2.prior_dropout == 1.0 and control.stage2.stale_prior == 0.0
    assert control.paper.seeds == config.paper.seeds and [b.name for b in control.bases] == ["geometric", "lss"]
    assert control.model.open_gate == config.model.confidence  # the confidence blend held open: its own path
    assert control.out_dir != config.out_dir and control.results_dir != config.results_dir
    for base in config.bases:
        assert stage1_settings(control, base) == stage1_settings(config, base)


def test_a_training_set_routes_each_frame_to_its_own_dataset_and_map(tmp_path: Path, monkeypatch) -> None:
    from nmp.training.data import SimDataset, TrainingSet

    def dataset(name: str, map_id: str) -> Path:
        root = tmp_path / name
        root.mkdir()
        scenes = [f"scenes/a0-t{k}" for k in range(2)]
        (root / "splits.json").write_text(json.dumps({"train": scenes, "chronological": scenes}))
        records = [{"scene": s, "area": "area-0", "traversal": k, "start_time": k} for k, s in enumerate(scenes)]
        (root / "manifest.json").write_text(json.dumps({"map_id": map_id, "traversals": records}))
        return root

    monkeypatch.setattr(SimDataset, "image_hw", property(lambda self: (32, 88)))
    both = TrainingSet(dataset("city", "city-0"), [("real", dataset("real", "real-1"))])
    assert both.scenes("train") == ["scenes/a0-t0", "scenes/a0-t1", "real::scenes/a0-t0", "real::scenes/a0-t1"]
    # the same area name in two maps is two areas, each driven as its own stream
    assert {both.record(s)["area"] for s in both.scenes("train")} == {"area-0", "real::area-0"}
    ref = FrameRef("real::scenes/a0-t1", 0, "real::area-0", 1, "clear", 0.0)
    assert (
        both.map_id_of(ref) == "real-1" and both.map_id_of(FrameRef("scenes/a0-t1", 0, "area-0", 1, "", 0)) == "city-0"
    )
    assert both.names == ["city", "real"]
    with pytest.raises(ValueError, match="as another map"):
        TrainingSet(tmp_path / "city", [("again", tmp_path / "city")])


def test_code_digest_follows_the_contract_modules_the_numbers_import(tmp_path: Path) -> None:
    from nmp.training.sources import code_digest, digested_sources

    def write(rel: str, text: str) -> None:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)

    write("contract/__init__.py", "")
    write("contract/geometry.py", "from nmp.contract import units\nX = 1\n")
    write("contract/units.py", "M = 1\n")
    write("contract/api.py", "ROUTE = '/v1'\n")
    write("model/net.py", "from nmp.contract.geometry import X\n")
    write("training/cli.py", "import nmp.contract.api\n")  # a CLI: not a source of the numbers
    listed = {p.relative_to(tmp_path).as_posix() for p in digested_sources(tmp_path)}
    assert listed == {"contract/__init__.py", "contract/geometry.py", "contract/units.py", "model/net.py"}
    before = code_digest(tmp_path)
    write("contract/api.py", "ROUTE = '/v2'\n")
    assert code_digest(tmp_path) == before  # service work leaves the committed results current
    write("contract/units.py", "M = 2\n")  # imported through geometry
    assert code_digest(tmp_path) != before


def test_the_repository_digest_covers_geometry_but_not_the_rest_contract() -> None:
    from nmp.training.sources import digested_sources

    listed = {p.relative_to(REPO).as_posix() for p in digested_sources(REPO)}
    assert {"contract/geometry.py", "contract/scene.py", "model/nmp.py", "training/evaluate.py"} <= listed
    assert "contract/wire.py" in listed  # Table 7 measures the bytes of its tiles and deltas
    assert not listed & {"contract/api.py", "training/pipeline.py"}


def test_the_summary_is_regenerated_from_the_committed_tables(tmp_path: Path) -> None:
    """results/paper/summary.md (which the README links to) is written from the tables' records: the same rows
    as the committed one, and every target line of the records it summarises."""
    import shutil

    from nmp.training.pipeline import write_summary

    results = REPO / "results" / "paper"
    records = {}
    for table in ("table1", "table4", "table6"):
        if (results / table / "results.json").exists():
            (tmp_path / table).mkdir()
            shutil.copy(results / table / "results.json", tmp_path / table / "results.json")
            records[table] = json.loads((results / table / "results.json").read_text())
    summary = write_summary(tmp_path).read_text()

    def rows(text: str) -> list[str]:
        return [line for line in text.splitlines() if line.startswith("|")]

    assert rows(summary) == rows((results / "summary.md").read_text()) and rows(summary)
    assert all(t in summary.splitlines() for r in records.values() for t in r.get("targets", []))


def test_the_model_section_sets_nmp_config_fields_directly(tmp_path: Path) -> None:
    """[model] keys are NMPConfig's fields: one the section never named before (ma_alpha) reaches every model that
    reads the prior; a matched baseline keeps the default, and the switches a preset owns are refused."""
    from nmp.model import NMPConfig

    text = (REPO / "configs" / "tiny.toml").read_text()
    path = tmp_path / "alpha.toml"
    path.write_text(text.replace("[model]", "[model]\nma_alpha = 0.25", 1))
    config = load_config(path)
    base = config.base("geometric")
    assert config.model.nmp_config(base, "moving_average").ma_alpha == 0.25
    assert config.model.nmp_config(base, config.model.nmp_preset).ma_alpha == 0.25
    assert config.model.nmp_config(base, "baseline").ma_alpha == NMPConfig().ma_alpha
    path.write_text(text.replace("[model]", '[model]\nfusion = "none"', 1))
    with pytest.raises(ConfigError, match="model.fusion"):
        load_config(path)


def test_a_variant_is_the_main_config_with_its_fields_replaced_in_its_own_folders() -> None:
    from nmp.training.config import ConfigError, VariantSpec, load_config

    config = load_config(REPO / "configs" / "paper.toml")
    model = {"channels": 16, "bev_x_range": (-51.0, 51.0)}
    v = VariantSpec(name="wide", table="table3", model=model, stage1={"epochs": 1}, data={"gt_range": "102x51"})
    wide = config.variant(v)
    assert wide.model.channels == 16 and wide.stage1.epochs == 1 and wide.stage2 == config.stage2
    assert wide.model.c2p_heads == config.model.c2p_heads  # the rest is the main config's
    assert wide.out_dir == config.out_dir / "variants" / "wide" and wide.ship_dir is None
    assert wide.results_dir == config.results_dir / "variants" / "wide"
    assert [b.name for b in wide.bases] == [config.paper.ablation_base] and wide.paper.seeds == config.paper.seeds[:1]
    assert wide.data.path.name == f"{config.data.path.name}-wide" and wide.data.generate.gt_range == "102x51"
    assert wide.eval.heldout == [] and wide.eval.changing == [] and wide.paper.variants == []
    same_data = config.variant(VariantSpec(name="res", table="table7", model={"resolution_m": 1.2, "gt_scale": 8}))
    assert same_data.data == config.data  # no data fields: the main dataset
    main_base = config.base(config.paper.ablation_base)
    cheap = config.variant(VariantSpec(name="cheap", table="table3", encoder_kwargs={"lift_scale": 1}))
    assert cheap.base(main_base.name).encoder_kwargs == {**main_base.encoder_kwargs, "lift_scale": 1}
    assert config.base(main_base.name).encoder_kwargs == main_base.encoder_kwargs  # the main config untouched
    with pytest.raises(ConfigError, match="variant 'bad'"):
        config.variant(VariantSpec(name="bad", table="table7", model={"no_such_field": 1}))
    with pytest.raises(ConfigError, match="whole number"):
        config.variant(VariantSpec(name="bad", table="table3", model={"bev_x_range": (-50.0, 50.0)}))


def test_the_validation_cities_are_chosen_on_never_trained_or_tested_on() -> None:
    """``[[eval.validation]]``: real networks nothing trains on, in every pipeline's validation sets (a variant's
    too), refused when they are a test set or a network trained or tested on; not in the steps' keys."""
    from nmp.training.config import ConfigError, load_config
    from nmp.training.pipeline import Pipeline

    config = load_config(REPO / "configs" / "paper.toml")
    cities = [d.name for d in config.eval.validation]
    assert cities == ["cologne8", "ingolstadt21"]
    names = [d.name for d in Pipeline(config).validation]
    assert names == ["braunschweig", "a10-motorway", *cities]
    assert "berlin" not in names and config.data.name not in names
    variant = config.variant(next(v for v in config.paper.variants if v.name == "epochs-2"))
    assert [d.name for d in Pipeline(variant).validation] == names  # a variant chooses on the same sets
    ranged = config.variant(next(v for v in config.paper.variants if v.name == "range-102x51"))
    assert [d.name for d in ranged.eval.validation] == ["cologne8-range-102x51", "ingolstadt21-range-102x51"]
    assert {d.generate.gt_range for d in ranged.eval.validation} == {"102x51"}  # rendered at its GT range
    raw = config.model_dump()
    for world in ("berlin", "braunschweig", "procedural:0", "procedural-irregular:1"):
        bad = {**raw["eval"]["validation"][0], "generate": {**raw["eval"]["validation"][0]["generate"], "world": world}}
        with pytest.raises((ValueError, ConfigError), match="test set|trained or tested on"):
            type(config).model_validate({**raw, "eval": {**raw["eval"], "validation": [bad]}})
    twice = {**raw["eval"], "validation": [raw["eval"]["validation"][0]] * 2}
    with pytest.raises(ValueError, match="unique"):
        type(config).model_validate({**raw, "eval": twice})
    fewer = config.model_copy(update={"eval": config.eval.model_copy(update={"validation": []})})
    base, data = config.bases[0], config.data
    assert Pipeline(fewer)._step_key(base, "gru", 0, data) == Pipeline(config)._step_key(base, "gru", 0, data)


def test_a_variant_of_a_table_that_takes_none_fails_before_anything_trains(tmp_path: Path) -> None:
    from nmp.training import pipeline as pl
    from nmp.training.config import VariantSpec

    config = load_config(REPO / "configs" / "tiny.toml", out_dir=str(tmp_path / "out"))
    bad = config.model_copy(
        update={"paper": config.paper.model_copy(update={"variants": [VariantSpec(name="x", table="table1")]})}
    )
    with pytest.raises(
        ConfigError, match="table 'table1' takes no variants; those that do: .*table7 \\(prior resolution\\)"
    ):
        pl.Pipeline(bad, progress=False)
    assert {v.table for v in config.paper.variants} <= {n for n in tables.names() if tables.get(n).variants}


def test_distance_bands_take_columns_ahead_and_behind() -> None:
    from types import SimpleNamespace

    from nmp.contract.geometry import BevSpec
    from nmp.training.evaluate import _bands

    model = SimpleNamespace(config=SimpleNamespace(gt_bev=BevSpec((-51.0, 51.0), (-25.5, 25.5), 0.15)))
    bands = _bands(model, [30.0, 50.0, 80.0])
    assert set(bands) == {"0-30", "30-50", "50-80"}
    assert [int(bands[b].sum()) for b in ("0-30", "30-50", "50-80")] == [400, 266, 14]  # both sides of the car
    assert bands["0-30"][:340].sum() == bands["0-30"][340:].sum()  # as many behind as ahead
    assert _bands(model, []) == {}


def test_a_variant_shares_the_main_stage1_only_when_its_base_is_the_same(tmp_path, monkeypatch) -> None:
    from nmp.training import pipeline as pl
    from nmp.training.config import VariantSpec, load_config

    config = load_config(REPO / "configs" / "paper.toml", out_dir=str(tmp_path / "out"))
    main = pl.Pipeline(config, progress=False)
    trained: list[str] = []
    monkeypatch.setattr(main, "train_stage1", lambda base: trained.append(f"main {base.encoder_kwargs}"))
    monkeypatch.setattr(pl, "train_stage1", lambda cfg, base, progress: trained.append(f"own {base.encoder_kwargs}"))
    monkeypatch.setattr(pl, "ensure_data", lambda data, log=None: data.path)
    base = config.paper.ablation_base
    for v in (
        VariantSpec(name="same", table="change", stage2={"stale_prior": 0.1}),
        VariantSpec(name="gated", table="change", model={"prior_gate": True}),  # a fusion field: stage 2 only
        VariantSpec(name="cheap", table="table3", encoder_kwargs={"lift_scale": 1}),
    ):
        variant = pl.Pipeline(config.variant(v), progress=False, main=main)
        variant.train_stage1(variant.config.base(base))
    kwargs = config.base(base).encoder_kwargs
    cheap = {**kwargs, "lift_scale": 1}
    assert trained == [f"main {kwargs}", f"main {kwargs}", f"own {cheap}"]
    assert (tmp_path / "out" / "variants" / "same" / "runs" / f"{base}-stage1").is_symlink()
    assert (tmp_path / "out" / "variants" / "gated" / "runs" / f"{base}-stage1").is_symlink()
    assert not (tmp_path / "out" / "variants" / "cheap" / "runs" / f"{base}-stage1").exists()


def test_variants_with_one_stage1_apart_from_the_main_train_it_once(tmp_path, monkeypatch) -> None:
    """epochs-2 / 4 / 6 and stage1-4 share a 4-epoch stage 1 that is not the main one: one of them trains it and
    the rest link it — the one that has it finished (here or committed), else the first in config order."""
    from nmp.training import pipeline as pl
    from nmp.training.stage1 import stage1_settings

    config = load_config(
        REPO / "configs" / "paper.toml", out_dir=str(tmp_path / "out"), results_dir=str(tmp_path / "results")
    )
    variants = {v.name: config.variant(v) for v in config.paper.variants}
    four = ["epochs-2", "epochs-4", "epochs-6", "stage1-4"]
    base = config.base(config.paper.ablation_base)
    assert len({json.dumps(stage1_settings(variants[n], base), sort_keys=True, default=str) for n in four}) == 1

    def owners(main: pl.Pipeline) -> set[str]:
        return {pl.Pipeline(variants[n], progress=False, main=main)._stage1_owner(base).config.name for n in four}

    assert owners(pl.Pipeline(config, progress=False)) == {"paper-epochs-2"}  # none made yet: the first
    committed = variants["stage1-4"].results_dir / "runs" / f"{base.name}-stage1"
    committed.mkdir(parents=True)
    (committed / "settings.json").write_text(pl._settings_text(stage1_settings(variants["stage1-4"], base)))
    (committed / "model.pt").write_bytes(b"weights")
    trained: list[str] = []
    monkeypatch.setattr(pl, "train_stage1", lambda cfg, base, progress: trained.append(cfg.name))
    monkeypatch.setattr(pl, "ensure_data", lambda data, log=None: data.path)
    main = pl.Pipeline(config, progress=False)
    assert owners(main) == {"paper-stage1-4"}  # the one committed finished
    for name in four:
        pl.Pipeline(variants[name], progress=False, main=main).train_stage1(base)
    assert set(trained) == {"paper-stage1-4"}
    link = variants["epochs-2"].run_dir(base.name, "stage1")
    assert link.is_symlink() and link.resolve() == variants["stage1-4"].run_dir(base.name, "stage1").resolve()
    assert (link / "model.pt").read_bytes() == b"weights"  # carried back from the commit, then shared


def test_a_variant_shares_the_main_baseline_when_only_prior_settings_differ(tmp_path, monkeypatch) -> None:
    from nmp.training import pipeline as pl
    from nmp.training.config import VariantSpec, load_config

    config = load_config(REPO / "configs" / "paper.toml", out_dir=str(tmp_path / "out"))
    main = pl.Pipeline(config, progress=False)
    trained: list[str] = []  # each call: a finished run is not trained again, so a repeat costs nothing
    built_on: dict[str, Path | None] = {}  # what each +NMP run was handed as its matched baseline

    def main_stage2(base, preset, seed):
        trained.append(f"main {preset}")
        return Path(f"main-{preset}.pt")

    def train(cfg, base, preset, seed, progress, baseline_path=None):
        trained.append(f"{cfg.name} {preset}")
        if preset != "baseline":
            built_on[cfg.name] = baseline_path
        return Path(f"{cfg.name}-{preset}.pt")

    monkeypatch.setattr(main, "stage2", main_stage2)
    monkeypatch.setattr(pl, "train_stage2", train)
    base = config.paper.ablation_base
    variants = (
        VariantSpec(name="stale", table="change", stage2={"stale_prior": 0.25}),
        VariantSpec(name="gated", table="change", model={"prior_gate": True}, stage2={"prior_dropout": 0.2}),
        VariantSpec(name="slower", table="change", stage2={"lr": 1e-4}),  # trains the baseline differently
    )
    shared = {}
    for v in variants:
        variant = pl.Pipeline(config.variant(v), progress=False, main=main)
        for preset in ("baseline", variant.config.model.nmp_preset):
            variant.stage2(variant.config.base(base), preset, 0)
        shared[variant.config.name] = variant.run_path(variant.config.base(base), "stage2-baseline-s0")
    nmp = config.model.nmp_preset
    assert list(dict.fromkeys(trained)) == [
        "main baseline",
        f"paper-stale {nmp}",
        f"paper-gated {nmp}",
        "paper-slower baseline",
        f"paper-slower {nmp}",
    ]
    # a +NMP run builds on the matched baseline of its own pipeline: the main one where shared, its own where not
    assert built_on == {
        "paper-stale": shared["paper-stale"],
        "paper-gated": shared["paper-gated"],
        "paper-slower": Path("paper-slower-baseline.pt"),
    }
    runs = tmp_path / "out" / "variants"
    assert (runs / "stale" / "runs" / f"{base}-stage2-baseline-s0").is_symlink()
    assert not (runs / "slower" / "runs" / f"{base}-stage2-baseline-s0").exists()


def test_only_the_variants_and_bases_asked_for_train_the_rest_is_missing(tmp_path, monkeypatch) -> None:
    from nmp.training import pipeline as pl
    from nmp.training.config import load_config
    from nmp.training.tables import change as change_table

    out = tmp_path / "out"  # and no committed steps
    config = load_config(REPO / "configs" / "paper.toml", out_dir=str(out), results_dir=str(out / "results"))
    loaded: list[str] = []

    def load(self, base, preset, seed, data):  # what would train and evaluate
        loaded.append(f"{self.config.name} {base.name} {data.name}")
        return None, SimpleNamespace(map_id="m"), None, None, None

    exact = {"methods": {"baseline": {"miou": 1.0}, "nmp": {"miou": 2.0}}}
    monkeypatch.setattr(pl.Pipeline, "_load_for_eval", load)
    monkeypatch.setattr(change_table, "evaluate_change", lambda *a, **k: {"by_kind": {}})
    monkeypatch.setattr(pl, "evaluate_models", lambda *a, **k: {"exact": exact})
    pipe = pl.Pipeline(config, progress=False, variants=frozenset({"no-confidence"}), bases=frozenset({"geometric"}))
    rows = tables.get("change").rows(pipe)
    changing, main = config.eval.changing[0].name, config.data.name
    # the unchanged validation sets, what doubting the map costs: the trained networks' held-out areas, the cities
    validation = [v.name for v in (*config.train_also, *config.eval.validation)]
    assert loaded == [
        f"paper geometric {changing}",
        f"paper geometric {main}",
        f"paper-no-confidence geometric {changing}",
        f"paper-no-confidence geometric {main}",
        # the changing validation sets: only stale-prior candidates (no-confidence is not one), beside the unchanged
        f"paper geometric {validation[0]}-changing",
        *(f"paper geometric {v}" for v in validation),
        *(f"paper geometric {v}-changing" for v in validation[1:]),
    ]
    assert sorted(rows[changing]) == ["geometric", "geometric (no-confidence)"]
    assert sorted(rows[f"{validation[0]}-changing"]) == ["geometric"]
    others = {v.name for v in config.paper.variants if v.table == "change"} - {"no-confidence"}
    assert {m.split(":")[0] for m in pipe.missing if ":" in m} == {f"paper-{v}" for v in others}
    assert f"change-lss-{config.model.nmp_preset}-s0-{changing}" in pipe.missing
    with pytest.raises(KeyError, match="unknown variants"):
        pl.run_tables(config, ["change"], progress=False, variants=["no-such-variant"])


def _table_record(results: dict, seeds: tuple[int, ...] = (0,)) -> dict:
    """A table's record as ``run_tables`` writes it, around ``results``: what the report renders."""
    return {
        "command": "nmp-train paper",
        "commit": "c",
        "config": "paper",
        "config_digest": "d",
        "code_digest": "e",
        "digest": "f",
        "threads": 2,
        "seconds": 60.0,
        "seeds": list(seeds),
        "timings": {},
        "results": results,
    }


def test_table3_targets_compare_the_rows_of_one_network() -> None:
    _table3 = tables.get("table3").markdown

    def row(range_m, lift, decoder, gain, near=40.0, far_prior=None):
        reach = [b for b, start in (("0-30", 0), ("30-50", 30), ("50-80", 50)) if range_m[0] / 2 > start]
        band = {"baseline": {"miou": 10.0}, "nmp": {"miou": 30.0}}
        exact = {
            "methods": {"baseline": {"miou": 40.0}, "nmp": {"miou": 40.0 + gain}},
            "gain": {"miou": gain},
            "by_band": {"0-30": {"baseline": {"miou": near}, "nmp": {"miou": near + gain}}}
            | {b: band for b in reach[1:]},
            "by_band_prior": {b: {"nmp": {"miou": far_prior or 45.0}, "baseline": {"miou": near + 1.5}} for b in reach},
        }
        network = {"cell_m": 0.6, "lift_scale": lift, "decoder_channels": decoder}
        return {"range_m": range_m, "network": network, "exact": exact}

    record = _table_record(
        {
            "main": row([60.0, 30.0], 2, 16, 20.0),  # the full network: a reference, not in the targets
            "range-60x30": row([60.0, 30.0], 1, 8, 15.0),
            "range-102x51": row([102.0, 51.0], 1, 8, 17.0),
            "range-162x102": row([162.0, 102.0], 1, 8, 19.0, near=41.0, far_prior=42.0),
        }
    )
    markdown, targets = _table3(record)
    assert "| main | 60 × 30 | 0.6 m cells, lift ×2, decoder 16 |" in markdown
    assert targets[0] == (
        "- the gain grows with the range: +15.00 (60 × 30 m) → +17.00 (102 × 51 m) → +19.00 (162 × 102 m) "
        "mIoU: **met**."
    )
    assert "range-162x102" in targets[1] and "42.00" in targets[1] and "41.00" in targets[1] and "**met**" in targets[1]
    assert targets[1].endswith("on those same frames its 0-30 m band is 42.50.")
    assert "| 10.00 / 30.00 (to 51 m) |" in markdown  # a 102 m BEV reaches 1 m into the 50-80 m band
    record["results"]["range-60x30"]["exact"]["gain"]["miou"] = 18.0
    assert "**missed**" in _table3(record)[1][0]
    # Without the 162 x 102 m row no row reaches the whole far band: the target is not measured (102 m: 45 > 41)
    del record["results"]["range-162x102"]
    record.update(complete=False, missing_steps=["paper-range-162x102: geometric-nmp-s0-city0-range-162x102"])
    targets = _table3(record)[1]
    assert "**not measured**" in targets[1] and "ends 51 m out" in targets[1]
    assert targets[0].endswith("so far (a partial table: the rows still to run are above).")
    # Before the cheaper 60 x 30 m row is made, the full network's main row still stays out of the targets
    del record["results"]["range-60x30"]
    targets = _table3(record)[1]
    assert not any("the gain grows" in t for t in targets)  # one row of the cheaper network: nothing to compare


@pytest.mark.parametrize("name", ["paper.toml", "tiny.toml"])
def test_every_configured_model_builds(name: str) -> None:
    """Each variant's stage-2 models (matched baseline and +NMP) can be built: a bad combination fails here, not
    an hour into `make paper` (a gated fusion's baseline once did)."""
    from nmp.model import NMPModel
    from nmp.training.config import load_config

    config = load_config(REPO / "configs" / name)
    for cfg in [config, *(config.variant(v) for v in config.paper.variants)]:
        for base in cfg.bases:
            for preset in ("baseline", cfg.model.nmp_preset):
                NMPModel(cfg.model.nmp_config(base, preset))


def test_make_paper_makes_the_tables_that_choose_a_default_before_those_that_train_with_it() -> None:
    """A fresh retrain (make paper) learns each default before it trains the tables at the defaults."""
    order = tables.names()
    choosers = ("table7", "table6", "epochs", "change")
    assert order[: len(choosers)] == choosers
    assert order.index("table1") < min(order.index(t) for t in ("table4", "table2", "table8", "table3"))


def test_the_paper_config_uses_the_prior_resolution_its_table7_picks() -> None:
    """The committed Table 7 justifies the default prior resolution: a rerun that picks another cell size fails here
    until the config moves (which retrains every table)."""
    from nmp.training.config import load_config
    from nmp.training.tables.table7 import table7_choice

    config = load_config(REPO / "configs" / "paper.toml")
    record = json.loads((REPO / config.results_dir / "table7" / "results.json").read_text())
    if not any(r.get("validation") for r in record["results"].values()):
        pytest.xfail("the committed Table 7 predates the real-road validation split: it makes no choice yet")
    choice = table7_choice(record)
    assert choice is not None
    assert record["results"][choice]["resolution_m"] == config.model.resolution_m


def test_table7_picks_on_the_validation_sets_within_the_uplink_budget_never_on_the_test_areas() -> None:
    from nmp.contract.wire import UPLINK_BUDGET_MB_PER_KM
    from nmp.training.tables.table7 import table7_choice

    _table7 = tables.get("table7").markdown

    def row(resolution_m, nmp, uplink, validation, no_prior=(39.0, 39.8)):  # mIoU per seed, the baseline 40 in all
        methods = {"baseline": {"miou": 40.0}, "nmp": {"miou": nmp[0]}, "nmp_no_prior": {"miou": no_prior[0]}}
        exact = {"methods": methods, "gain": {"miou": nmp[0] - 40.0}}
        by_seed = {
            str(i): {"baseline": 40.0, "nmp": v, "nmp_no_prior": n} for i, (v, n) in enumerate(zip(nmp, no_prior))
        }
        storage = {"stored_mb_per_km2": 100.0 / resolution_m**2, "uplink_mb_per_km": uplink}

        def seeds(baseline: float, shift: float) -> dict:
            return {
                str(i): {"baseline": baseline, "nmp": v + shift, "nmp_no_prior": baseline}
                for i, v in enumerate(validation)
            }

        val = {"real-a": seeds(30.0, 0.0), "real-b": seeds(32.0, 2.0)}
        return {"resolution_m": resolution_m, "validation": val, "exact": exact, "by_seed": by_seed, "storage": storage}

    record = _table_record(
        {
            # the most accurate everywhere, but over the budget
            "res-0.3": row(0.3, [70.0, 72.0], 2 * UPLINK_BUDGET_MB_PER_KM, [60.0, 60.0]),
            # the best on the test areas (67.0), not on the validation sets (52.0)
            "main": row(0.6, [66.0, 68.0], UPLINK_BUDGET_MB_PER_KM, [50.0, 52.0]),
            # worse on the test areas (66.0), the best on the validation sets (54.0): it is the choice
            "res-1.2": row(1.2, [69.0, 63.0], 1.0, [53.0, 53.0]),
        },
        seeds=(0, 1),
    )
    assert table7_choice(record) == "res-1.2"
    markdown, targets = _table7(record)
    row_main = (
        "| main | 0.6 | 2 | 31.00 | 52.00 | 40.00 ± 0.00 | 67.00 ± 1.41 | 27.00 ± 1.41 | 39.40 ± 0.57 | -0.60 ± 0.57 "
        "| 277.78 | 8.00 |"
    )
    assert row_main in markdown
    assert targets[0].startswith("- res-0.3 (0.3 m) against the default (0.6 m): +NMP +4.00 mIoU (gain +4.00)")
    assert "4.00× the storage and 2.00× the uplink" in targets[0]
    assert targets[-2] == (
        "- within the uplink budget (8 MB/km): 0.6 m, 1.2 m (over it: 0.3 m); of those the best +NMP on the "
        "validation sets is 1.2 m (54.00; on the test areas 66.00 ± 4.24, 2 seeds), not the default (67.00 ± 1.41)."
    )
    # The no-prior control for the choice, stated beside it
    assert targets[-1].startswith("- where there is no prior yet, 1.2 m's +NMP is -0.60 mIoU against its own")
    # The validation sets move, the choice follows; the test areas' numbers never do
    record["results"]["main"]["validation"]["real-a"]["1"]["nmp"] = 65.0
    assert table7_choice(record) == "main" and _table7(record)[1][-2].endswith("the default.")
    record["results"]["res-1.2"]["by_seed"]["0"]["nmp"] = 99.0
    assert table7_choice(record) == "main"
    # A record without validation results: no choice at all
    for r in record["results"].values():
        del r["validation"]
    assert table7_choice(record) is None
    assert _table7(record)[1][-1].endswith("Table 7 makes no choice (the test areas never pick).")


def test_a_run_is_carried_only_when_the_same_settings_made_it_and_it_is_further_on(tmp_path) -> None:
    from nmp.training.pipeline import _carry

    def run(name: str, settings: str, *, epoch: int | None = None, weights: bytes | None = None) -> Path:
        folder = tmp_path / name
        folder.mkdir()
        (folder / "settings.json").write_text(settings)
        if epoch is not None:
            torch.save({"epoch": epoch}, folder / "state.pt")
        if weights is not None:
            (folder / "model.pt").write_bytes(weights)
        return folder

    committed = tmp_path / "committed"
    after_two = run("after-two", "now", epoch=2)
    assert _carry(after_two, committed)  # an unfinished run travels as its last epoch's state
    assert torch.load(committed / "state.pt")["epoch"] == 2 and not (committed / "model.pt").exists()
    assert not _carry(after_two, committed)  # not further on
    assert not _carry(run("after-one", "now", epoch=1), committed)
    assert not _carry(run("older-code", "then", weights=b"old"), committed, "now")  # not what is asked for now
    assert _carry(run("finished", "now", epoch=4, weights=b"done"), committed, "now")
    assert (committed / "model.pt").read_bytes() == b"done" and not (committed / "state.pt").exists()
    assert not _carry(run("after-three", "now", epoch=3), committed)  # a finished run is never set back
    local = run("local", "then", weights=b"old")  # this machine's run of older code: replaced by the committed one
    assert _carry(committed, local, "now")
    assert (local / "model.pt").read_bytes() == b"done" and (local / "settings.json").read_text() == "now"
    assert not _carry(tmp_path / "absent", committed)


def test_carry_commits_only_the_runs_the_config_asks_for_now(tmp_path: Path) -> None:
    from nmp.training.pipeline import _settings_text, carry_runs
    from nmp.training.stage1 import stage1_settings
    from nmp.training.stage2 import stage2_settings

    config = load_config(REPO / "configs" / "tiny.toml")
    config = config.model_copy(update={"out_dir": tmp_path / "out", "results_dir": tmp_path / "results"})
    config = config.model_copy(update={"paper": config.paper.model_copy(update={"capacity_control": False})})
    base = config.bases[0]
    older = config.model_copy(update={"stage1": config.stage1.model_copy(update={"epochs": config.stage1.epochs + 1})})

    def run(name: str, settings: dict) -> None:
        folder = config.out_dir / "runs" / name
        folder.mkdir(parents=True)
        (folder / "settings.json").write_text(_settings_text(settings))
        (folder / "model.pt").write_bytes(b"weights")

    run("stage1-now", stage1_settings(config, base))
    run("stage2-now", stage2_settings(config, base, "c2p", 1))
    run("stage1-older-config", stage1_settings(older, base))  # the same code, a stage 1 the config no longer trains
    run("stage2-older-config", stage2_settings(older, base, "c2p", 1))
    run("stage2-older-code", {**stage2_settings(config, base, "gru", 0), "code": "0" * 16})
    torn = config.out_dir / "runs" / "torn"
    torn.mkdir()
    (torn / "settings.json").write_text('{"stage2_se')  # a write cut short: skipped, not a crash
    carried = carry_runs(config, variants=[])
    assert sorted(p.name for p in carried) == ["stage1-now", "stage2-now"]
    assert sorted(p.name for p in (config.results_dir / "runs").iterdir()) == ["stage1-now", "stage2-now"]


def _change_rows(stale: list[float], fresh: list[float], baseline: list[float]) -> dict:
    return {
        str(j): {"nmp": {"miou": s}, "nmp_fresh": {"miou": f}, "baseline": {"miou": b}}
        for j, (s, f, b) in enumerate(zip(stale, fresh, baseline))
    }


def test_the_change_targets_hold_the_default_model_to_its_changed_and_unchanged_roads() -> None:
    """Stale within 2 of the baseline and within 1 of the fresh prior by traversal 2; unchanged roads within 1."""
    from nmp.training.tables.change import UNCHANGED_REFERENCE, _change_targets

    ref = UNCHANGED_REFERENCE["geometric"]
    static = {"data": "city0", "nmp": ref - 0.9}
    good = _change_targets("c", "geometric", _change_rows([40, 44, 49], [48, 49, 49.5], [41.5, 41, 41]), static)
    assert [line.endswith("**met**.") for line in good] == [True, True, True]
    late = _change_targets("c", "geometric", _change_rows([40, 44, 47, 49], [48, 49, 49.5, 49.5], [41] * 4), static)
    assert late[2].endswith("**missed**.")  # recovered at traversal 3, one too late
    worse = _change_targets("c", "geometric", _change_rows([39.4, 49], [48, 49.5], [41.5, 41]), static)
    assert worse[1].endswith("**missed**.")  # 2.1 below the matched baseline on the first drive after the change
    taxed = _change_targets(
        "c", "geometric", _change_rows([40, 49], [48, 49.5], [41, 41]), {**static, "nmp": ref - 1.1}
    )
    assert taxed[0].endswith("**missed**.")  # costs more than 1 mIoU where the road did not change
    variant = _change_targets("c", "geometric (stale-prior)", _change_rows([40, 49], [48, 49.5], [41, 41]), static)
    assert len(variant) == 2  # a variant is measured, not held to the default's unchanged-road target
    rows = _change_rows([40, 49], [48, 49.5], [41, 41])
    cheap = _change_targets("c", "geometric", rows, static, without={"nmp": static["nmp"] + 0.95})
    dear = _change_targets("c", "geometric", rows, static, without={"nmp": static["nmp"] + 1.05})
    # the matched side: the same model without the change handling, one line more, 1 mIoU allowed
    assert len(cheap) == 4 and cheap[1].endswith("**met**.") and dear[1].endswith("**missed**.")


def test_the_changing_validation_sets_are_the_validation_networks_changed() -> None:
    from nmp.training.config import load_config
    from nmp.training.tables.change import change_candidate, validation_changing

    config = load_config(REPO / "configs" / "paper.toml")
    cities = {"cologne8-changing", "ingolstadt21-changing"}  # the [[eval.validation]] cities, every area
    assert validation_changing(config) == {"braunschweig-changing", "a10-motorway-changing", *cities}
    assert "city2-changing" not in validation_changing(config)  # a grid city never trained on: the test set
    bs = next(d for d in config.eval.changing if d.name == "braunschweig-changing")
    # another render seed would be another geography split: its "held-out" areas may have been trained on
    moved = bs.model_copy(update={"generate": bs.generate.model_copy(update={"seed": 9})})
    every = bs.model_copy(update={"areas": "all"})  # every area, the trained ones too
    cologne = next(d for d in config.eval.changing if d.name == "cologne8-changing")
    other_seed = cologne.model_copy(update={"generate": cologne.generate.model_copy(update={"seed": 9})})
    for wrong in (moved, every, other_seed):
        other = config.model_copy(update={"eval": config.eval.model_copy(update={"changing": [wrong]})})
        assert validation_changing(other) == set()
    candidates = {v.name for v in config.paper.variants if change_candidate(config, config.variant(v))}
    # the stale-prior fractions and the training drives of a city that changes; not no-confidence (the model)
    assert candidates == {"stale-prior", "stale-prior-0.1", "changes-seen", "changes-seen-no-stale"}
    elsewhere = config.model_copy(update={"data": config.data.model_copy(update={"areas": "all"})})
    assert not change_candidate(config, elsewhere)  # other scored areas are other data, not other training drives


def _stale_validation(
    stale: list[float], baseline: list[float], prior: float, unchanged: float, changes: list[str] | None = None
) -> dict:
    rows = _change_rows(stale, stale, baseline)
    for row in rows.values():
        for method in row.values():
            method["agreement"] = 50.0
    static = {"braunschweig": {"baseline": 40.0, "nmp": unchanged}, "a10-motorway": {"baseline": 50.0, "nmp": 52.0}}
    return {
        "by_kind": {"all": rows},
        "changes": [],
        "validation": True,
        "stale_prior": prior,
        "training_changes": changes or [],
        "static_validation": static,
    }


def test_the_change_table_picks_the_stale_prior_fraction_on_the_validation_sets() -> None:
    from nmp.training.tables.change import change_choice

    test_set = {"geometric": _stale_validation([30], [45], 0.0, 44.0)}
    for key in ("validation", "stale_prior", "training_changes", "static_validation"):
        del test_set["geometric"][key]
    record = _table_record(
        {
            "city2-changing": test_set,  # a test set: never part of the choice
            "braunschweig-changing": {
                "geometric": _stale_validation([35, 44], [41, 41], 0.0, 44.0),  # 6 below on the changed cells
                "geometric (stale-prior-0.1)": _stale_validation([39.5, 44], [41, 41], 0.1, 43.0),  # eligible, best
                "geometric (stale-prior)": _stale_validation([40, 44], [41, 41], 0.25, 42.0),  # eligible
            },
        }
    )
    assert change_choice(record) == "geometric (stale-prior-0.1)"
    text, findings = tables.get("change").markdown(record)
    assert findings[0] == (
        "- the change-training choice, on the validation sets: stale_prior 0.1, changes in training: none "
        "(geometric (stale-prior-0.1)); the paper config does **not** follow it yet."
    )
    assert "| braunschweig-changing | geometric (stale-prior-0.1) | 0.1 | none | -1.50 | 47.50 |" in text
    # training drives of a city that changes compete on the same terms: eligible and better where nothing changed
    seen = _stale_validation([40, 44], [41, 41], 0.0, 45.0, ["crossing-added", "road-works"])
    record["results"]["braunschweig-changing"]["geometric (changes-seen)"] = seen
    assert change_choice(record) == "geometric (changes-seen)"
    text, findings = tables.get("change").markdown(record)
    assert "stale_prior 0, changes in training: crossing-added, road-works (geometric (changes-seen))" in findings[0]
    assert findings[0].endswith("does **not** follow it yet.")  # same stale_prior as the main config, other drives
    del record["results"]["braunschweig-changing"]["geometric (changes-seen)"]
    assert not any("braunschweig-changing" in f for f in findings[1:])  # a validation set is held to no target
    # none eligible: the one closest to the stale-prior target, whatever it costs on unchanged roads
    worse = record["results"]["braunschweig-changing"]
    worse["geometric (stale-prior-0.1)"]["by_kind"]["all"]["0"]["nmp"]["miou"] = 38.0
    worse["geometric (stale-prior)"]["by_kind"]["all"]["0"]["nmp"]["miou"] = 38.5
    assert change_choice(record) == "geometric (stale-prior)"
    assert change_choice(_table_record({"city2-changing": test_set})) is None


def test_the_paper_config_trains_for_change_as_the_change_table_chose() -> None:
    from nmp.training.config import load_config
    from nmp.training.tables.change import change_choice, training_changes

    config = load_config(REPO / "configs" / "paper.toml")
    record = json.loads((REPO / config.results_dir / "change" / "results.json").read_text())
    if change_choice(record) is None:
        pytest.xfail("the committed change table predates the changing validation sets: it makes no choice yet")
    choice = change_choice(record)
    # the choice's rows on the changing validation sets (its test-set row carries no stale_prior)
    chosen = [r[choice] for r in record["results"].values() if r.get(choice, {}).get("validation")]
    assert chosen
    for row in chosen:
        assert row["stale_prior"] == config.stage2.stale_prior
        assert row.get("training_changes", []) == training_changes(config)


def test_table6_picks_the_fusion_on_the_validation_sets_never_on_the_test_sets() -> None:
    from nmp.training.tables.table6 import table6_choice

    def row(test: float, validation: dict[str, float]) -> dict:
        methods = {
            m: {"miou": v, **dict.fromkeys(("iou_divider", "iou_crossing", "iou_boundary"), v)}
            for m, v in (("baseline", 40.0), ("nmp", test))
        }
        return {"methods": methods, "gain": {"miou": test - 40.0}, "validation": validation}

    record = _table_record(
        {
            "city": {
                "c2p": row(60.0, {"real-a": 40.0, "real-b": 44.0}),  # best on the test set
                "nmp": row(58.0, {"real-a": 43.0, "real-b": 44.0}),  # best on the validation sets: chosen
            }
        }
    )
    assert table6_choice(record) == "nmp"
    text, targets = tables.get("table6").markdown(record)
    assert targets[-1].startswith("- the choice, on the validation sets: ") and "43.50" in targets[-1]
    for r in record["results"]["city"].values():
        r["validation"] = {}
    assert table6_choice(record) is None and "makes no choice" in tables.get("table6").markdown(record)[1][-1]


def test_the_paper_config_uses_the_fusion_its_table6_picks() -> None:
    """The committed Table 6 justifies the default fusion: a rerun that picks another fails here until the config
    moves (which retrains every table)."""
    from nmp.training.tables.table6 import table6_choice

    config = load_config(REPO / "configs" / "paper.toml")
    record = json.loads((REPO / config.results_dir / "table6" / "results.json").read_text())
    if table6_choice(record) is None:
        pytest.xfail("the committed Table 6 predates the real-road validation split: it makes no choice yet")
    assert table6_choice(record) == config.model.nmp_preset


def test_the_epochs_table_picks_on_the_validation_sets() -> None:
    from nmp.training.tables.epochs import epochs_choice

    def row(epochs: int, test: float, validation: dict[str, float], stage1: int = 4) -> dict:
        methods = {"baseline": {"miou": 40.0}, "nmp": {"miou": test}}
        baseline = {s: v - 5.0 for s, v in validation.items()}
        return {
            "stage1_epochs": stage1,
            "epochs": epochs,
            "validation": validation,
            "validation_baseline": baseline,
            "exact": {"methods": methods},
        }

    record = _table_record(
        {
            "main": row(4, 58.0, {"real-a": 41.0, "real-b": 43.0}),
            "epochs-6": row(6, 61.0, {"real-a": 40.0, "real-b": 42.0}),  # best on the test areas: not chosen
            "epochs-2": row(2, 55.0, {"real-a": 42.0, "real-b": 43.0}),  # best on the validation sets
            "stage1-8": row(4, 57.0, {"real-a": 41.5, "real-b": 42.5}, stage1=8),
        }
    )
    assert epochs_choice(record) == "epochs-2"
    text, findings = tables.get("epochs").markdown(record)
    assert findings == [  # the main row trains 4: the config does not follow the choice until it moves
        "- the choice, on the validation sets: stage 1 4, stage 2 2 epochs (epochs-2, mean +NMP 42.50); the paper "
        "config's training does **not** follow it yet (`[stage1] epochs = 4`, `[stage2] epochs = 4`)."
    ]
    assert text.index("| epochs-2 | 4 | 2 |") < text.index("| main | 4 | 4 |") < text.index("| epochs-6 | 4 | 6 |")
    assert text.index("| epochs-6 | 4 | 6 |") < text.index("| stage1-8 | 8 | 4 |")  # sorted by stage 1, then stage 2
    assert "| 42.50 | 37.50 | 40.00 | 55.00 |" in text  # validation mean, its matched baseline, the test columns
    record["results"]["main"]["validation"] = {"real-a": 44.0, "real-b": 44.0}
    assert (
        tables.get("epochs")
        .markdown(record)[1][0]
        .endswith("(main, mean +NMP 44.00); the paper config's training follows it.")
    )
    record["results"]["stage1-8"]["validation"] = {"real-a": 45.0, "real-b": 45.0}  # same stage 2, longer stage 1
    assert epochs_choice(record) == "stage1-8"
    assert "training does **not** follow it yet (`[stage1] epochs = 4`" in tables.get("epochs").markdown(record)[1][0]
    for r in record["results"].values():
        r["validation"] = {}
    assert epochs_choice(record) is None


def test_the_paper_config_trains_both_stages_as_long_as_its_epochs_table_picks() -> None:
    from nmp.training.tables.epochs import epochs_choice

    config = load_config(REPO / "configs" / "paper.toml")
    path = REPO / config.results_dir / "epochs" / "results.json"
    record = json.loads(path.read_text()) if path.is_file() else None
    if record is None or epochs_choice(record) is None:
        pytest.xfail("the epochs table has not been made with the real-road validation sets yet: no choice")
    chosen = record["results"][epochs_choice(record)]
    assert chosen["epochs"] == config.stage2.epochs
    assert chosen.get("stage1_epochs", config.stage1.epochs) == config.stage1.epochs  # older records: stage 1 as now


def test_eval_scenes_all_replays_every_area_and_scores_later_traversals(tmp_path: Path) -> None:
    """A held-out dataset (``areas="all"``): every traversal of every area replayed in chronological order,
    each area's first traversal only building the prior (replayed, not scored)."""
    from nmp.training.data import SimDataset

    records = [
        {"scene": f"scenes/a{a}-t{t}", "area": f"area-{a}", "traversal": t, "start_time": 10 * t + a}
        for t in range(3)
        for a in range(2)
    ]
    chronological = [r["scene"] for r in records]
    splits = {"train": [], "test_prior": [], "test": [], "chronological": chronological}
    (tmp_path / "splits.json").write_text(json.dumps(splits))
    (tmp_path / "manifest.json").write_text(json.dumps({"map_id": "m", "traversals": records}))
    replay, scored = SimDataset(tmp_path).eval_scenes("all")
    assert replay == chronological
    assert scored == {r["scene"] for r in records if r["traversal"] > 0}
    assert {"scenes/a0-t0", "scenes/a1-t0"}.isdisjoint(scored) and len(scored) == 4
