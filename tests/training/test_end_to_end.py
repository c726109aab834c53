"""The tiny configuration end to end (= ``make paper`` and ``make release`` at CI size): data, both stages for both
encoders and every seed and preset, the evaluations, the tables, the release, and resuming.

Checks that the outputs exist and are well-formed, not what the metrics are (a CI-sized run
learns little).
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
import torch

from nmp.model import load_checkpoint
from nmp.training import pipeline
from nmp.training.cli import main as nmp_train
from nmp.training.config import load_config
from nmp.training.eval_cli import main as nmp_eval
from nmp.training.features import encoder_digest
from nmp.training.pipeline import TABLES, table_digest, table_status
from nmp.training.report import PRESET_LABEL
from nmp.training.stage1 import train_stage1
from nmp.training.stage2 import stage2_name, train_stage2
from nmp.training.state import Run

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, Path]:
    """``configs/tiny.toml`` rewritten to put everything under a temporary folder; returns (config, out)."""
    out = tmp_path_factory.mktemp("train-tiny")
    text = (REPO / "configs" / "tiny.toml").read_text()
    text = text.replace('out_dir = "out/train-tiny"', f'out_dir = "{out}"\nship_dir = "{out / "ship"}"')
    text = text.replace('path = "out/train-tiny/data"', f'path = "{out / "data"}"')
    text = text.replace('path = "out/train-tiny/changing"', f'path = "{out / "changing"}"')
    text = text.replace('path = "out/train-tiny/second"', f'path = "{out / "second"}"')
    text = text.replace('"examples/straight-road/world.json"', f'"{REPO / "examples/straight-road/world.json"}"')
    text = re.sub(
        r'(\[\[bases\]\]\nname = "geometric")',
        r'\1\nship_base_as = "geo-base.pt"\nship_baseline_as = "geo-baseline.pt"\nship_nmp_as = "nmp.pt"',
        text,
    )
    config = out / "tiny.toml"
    config.write_text(text)
    assert nmp_train(["all", "--config", str(config), "--no-progress"]) == 0  # its wall time: results.json
    assert nmp_train(["release", "--config", str(config)]) == 0
    return config, out


METHODS = {"base", "baseline", "nmp", "nmp_intra", "nmp_no_prior"}
SUMMARY = {"iou_divider", "iou_crossing", "iou_boundary", "miou", "frames"}


def test_every_table_is_written_with_its_provenance(tiny) -> None:
    config_path, out = tiny
    config = load_config(config_path)
    for table in TABLES:
        folder = out / "results" / table
        record = json.loads((folder / "results.json").read_text())
        assert record["digest"] == table_digest(config, table)
        assert record["commit"] and record["config_digest"] and record["code_digest"]
        # a table scored on the first stage-2 seed alone says so (it once printed every seed of the config)
        one_seed = {"change", "epochs", "table2", "table3", "table6", "table8"}
        seeds = config.paper.seeds[:1] if table in one_seed else config.paper.seeds
        assert record["seeds"] == seeds and f"Stage-2 seeds: {seeds}" in (folder / "results.md").read_text()
        assert (folder / "results.md").read_text().startswith("# Table")
        assert record["targets"], "every table states its targets or findings"
        for png in folder.glob("*.png"):
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert list(folder.glob("*.png"))


def test_table1_has_every_seed_level_method_and_the_fair_gain(tiny) -> None:
    _, out = tiny
    t1 = json.loads((out / "results" / "table1" / "results.json").read_text())["results"]
    assert set(t1) == {"straight"} and set(t1["straight"]) == {"geometric", "lss"}
    for levels in t1["straight"].values():
        assert set(levels) == {"exact", "0.5 m / 0.5°"}
        for label, per_seed in levels.items():
            assert set(per_seed) == {"0", "1"}
            for r in per_seed.values():
                want = METHODS | {"capacity_control"} if label == "exact" else METHODS - {"nmp_intra"}
                assert set(r["methods"]) == want
                assert all(set(s) == SUMMARY for s in r["methods"].values())
                assert r["scored_frames"] > 0 and r["replayed_frames"] > r["scored_frames"]
                # the fair gain is against the matched baseline, not stage 1
                g = r["methods"]["nmp"]["miou"] - r["methods"]["baseline"]["miou"]
                assert r["gain"]["miou"] == pytest.approx(g, abs=1e-3)
                assert [int(k) for k in r["by_traversals"]] == [0, 1, 2]
                if label == "exact":  # the capacity-matched control: its own run, scored with no prior
                    g = r["methods"]["nmp"]["miou"] - r["methods"]["capacity_control"]["miou"]
                    assert r["gain_over_control"]["miou"] == pytest.approx(g, abs=1e-3)
        curve = levels["exact"]["0"]["by_prior_traversals"]
        assert {"0", "1", "2", "baseline", "nmp_no_prior"} <= set(curve)
        assert len({curve[k]["nmp"]["frames"] for k in "012"} | {curve["baseline"]["frames"]}) == 1


def test_stage2_runs_share_stage1_and_ship(tiny) -> None:
    _, out = tiny
    runs = out / "runs"
    for base in ("geometric", "lss"):
        stage1 = load_checkpoint(runs / f"{base}-stage1" / "model.pt")
        assert stage1.meta.trained and not stage1.config.uses_prior
        assert len(stage1.meta.extra["datasets"]) == 2  # [data] and [[train_also]], two maps
        for name in ("stage2", "stage2-nmp-s1", "stage2-baseline-s0", "stage2-baseline-s1"):
            stage2 = load_checkpoint(runs / f"{base}-{name}" / "model.pt")
            assert stage2.meta.trained and stage2.config.uses_prior == ("baseline" not in name)
            assert encoder_digest(stage1.model) == encoder_digest(stage2.model)
    assert (runs / "geometric-stage2-moving_average-s0" / "model.pt").is_file()  # the ablation
    control = out / "variants" / "capacity-control" / "runs"
    for base in ("geometric", "lss"):  # the control trains its own +NMP per seed, on the main stage 1 and baselines
        assert (control / f"{base}-stage1").is_symlink() and (control / f"{base}-stage2-baseline-s1").is_symlink()
        for name in ("stage2", "stage2-nmp-s1"):
            epoch = load_checkpoint(control / f"{base}-{name}" / "model.pt").meta.extra["history"]["0"]
            # every traversal driven blind: no frame ever read a prior
            assert epoch["blind_traversals"] > 0 and epoch["loss_first_traversal"] is None
            assert epoch["loss_later_traversals"] is None and epoch["prior_tiles"] == 0
    # stage 2 drives the train area of each map (one each), each writing the prior of its own map
    assert "stage 2 geometric (nmp, seed 0): 2 areas" in (runs / "geometric-stage2" / "train.log").read_text()
    ship = out / "ship"
    assert sorted(p.name for p in ship.iterdir()) == ["MODEL_CARD.md", "geo-base.pt", "geo-baseline.pt", "nmp.pt"]
    assert load_checkpoint(ship / "nmp.pt").meta.trained
    card = (ship / "MODEL_CARD.md").read_text()
    assert "| straight | geometric | +NMP |" in card and "commit" in card
    assert "When the prior reads empty for the whole drive" in card  # the no-prior control, whichever way it came out


def test_a_stage2_variant_shares_the_main_stage1_and_baseline(tiny) -> None:
    _, out = tiny
    shared = out / "variants" / "stale-prior"
    for name in ("runs/geometric-stage1", "features/geometric"):
        assert (shared / name).is_symlink() and (shared / name).resolve() == (out / name).resolve()
    assert (shared / "runs" / "geometric-stage2" / "model.pt").is_file()  # its own stage 2
    baseline = "runs/geometric-stage2-baseline-s0"  # and the main one's matched baseline
    assert (shared / baseline).is_symlink() and (shared / baseline).resolve() == (out / baseline).resolve()
    assert not (out / "variants" / "res-1.2" / "runs" / "geometric-stage1").is_symlink()  # another model: its own


def test_rerun_skips_current_tables_and_finished_runs(tiny) -> None:
    config_path, out = tiny
    before = {p: p.stat().st_mtime_ns for p in (*out.glob("runs/*/model.pt"), *out.glob("results/*/results.json"))}
    # a current table's page written by older report code is told again from its record, which stays as it is
    page = out / "results" / "table1" / "results.md"
    told = page.read_text()
    page.write_text("written by an older report\n")
    assert nmp_train(["paper", "--config", str(config_path), "--no-progress"]) == 0
    assert nmp_train(["stage2", "--config", str(config_path), "--no-progress", "--base", "lss", "--seed", "1"]) == 0
    after = {p: p.stat().st_mtime_ns for p in (*out.glob("runs/*/model.pt"), *out.glob("results/*/results.json"))}
    assert after == before
    assert page.read_text() == told


def test_a_table_that_gains_a_step_is_made_again_from_its_finished_steps(tiny, monkeypatch) -> None:
    config_path, out = tiny
    runs = {p: p.stat().st_mtime_ns for p in out.glob("**/runs/*/model.pt")}
    record = out / "results" / "table7" / "results.json"
    made = json.loads(record.read_text())
    argv = ["paper", "--config", str(config_path), "--no-progress", "--table", "table7"]
    monkeypatch.setattr(pipeline, "recipe_digest", lambda: "another recipe")  # as if training/pipeline.py changed
    assert nmp_train(argv) == 0
    again = json.loads(record.read_text())
    assert again["digest"] != made["digest"] and again["results"] == made["results"]
    assert {p: p.stat().st_mtime_ns for p in out.glob("**/runs/*/model.pt")} == runs  # nothing trained again
    monkeypatch.undo()
    assert nmp_train(argv) == 0
    assert json.loads(record.read_text())["digest"] == made["digest"]


def test_nmp_eval_by_path_reproduces_table1(tiny, tmp_path) -> None:
    _, out = tiny
    runs = out / "runs"
    t1 = json.loads((out / "results" / "table1" / "results.json").read_text())["results"]
    argv = ["--data", str(out / "data"), "--out", str(tmp_path / "eval"), "--cache", str(tmp_path / "cache")]
    argv += [
        "--stage1",
        str(runs / "lss-stage1" / "model.pt"),
        "--baseline",
        str(runs / "lss-stage2-baseline-s0" / "model.pt"),
    ]
    argv += ["--nmp", str(runs / "lss-stage2" / "model.pt"), "--no-progress"]
    assert nmp_eval(argv) == 0
    again = json.loads((tmp_path / "eval" / "metrics.json").read_text())["levels"]["exact"]
    table = dict(t1["straight"]["lss"]["exact"]["0"]["methods"])
    del table["capacity_control"]  # its own run's, which nmp-eval is not given
    assert again["methods"] == table
    assert nmp_eval([*argv[:-1], "--stage1", str(tmp_path / "missing.pt")]) == 2


def test_a_run_killed_after_an_epoch_resumes_to_the_same_weights(tiny, tmp_path, monkeypatch) -> None:
    config_path, out = tiny
    config = load_config(config_path, out_dir=str(tmp_path / "again"))
    base = config.base("geometric")
    # Share the rendered dataset; train stage 1 again in a fresh folder, "killed" after its first epoch.
    real_end_epoch = Run.end_epoch

    def end_epoch_then_die(self, epoch, *args, **kwargs):
        real_end_epoch(self, epoch, *args, **kwargs)
        if epoch == 0:
            raise KeyboardInterrupt

    monkeypatch.setattr(Run, "end_epoch", end_epoch_then_die)
    with pytest.raises(KeyboardInterrupt):
        train_stage1(config, base, progress=False)
    monkeypatch.setattr(Run, "end_epoch", real_end_epoch)
    resumed = load_checkpoint(train_stage1(config, base, progress=False)).model.state_dict()
    uninterrupted = load_checkpoint(out / "runs" / "geometric-stage1" / "model.pt").model.state_dict()
    for name, t in uninterrupted.items():
        torch.testing.assert_close(resumed[name], t, msg=name)


def test_committed_steps_are_reused_on_a_fresh_machine(tiny, tmp_path) -> None:
    """A fresh clone has results/ (committed) but no runs or features: assembling a table trains nothing.

    (The dataset path stays the same: a run's settings name it, as the relative ``out/data/…`` of a clone does.)
    """
    config_path, out = tiny
    fresh = tmp_path / "fresh"
    shutil.copytree(out / "results", fresh / "results")
    (fresh / "results" / "table4" / "results.json").unlink()  # a table whose steps are all committed
    config = fresh / "tiny.toml"
    config.write_text(config_path.read_text().replace(f'out_dir = "{out}"', f'out_dir = "{fresh}"'))
    assert nmp_train(["paper", "--config", str(config), "--table", "table4", "--no-progress"]) == 0
    assert not (fresh / "runs").exists() and not (fresh / "features").exists()
    again = json.loads((fresh / "results" / "table4" / "results.json").read_text())
    assert again["results"] == json.loads((out / "results" / "table4" / "results.json").read_text())["results"]


def test_a_partial_table_is_marked_trains_nothing_and_is_not_current(tiny, tmp_path) -> None:
    config_path, out = tiny
    fresh = tmp_path / "partial"
    control = Path("variants") / "capacity-control" / "steps"  # Table 1's capacity-matched control
    for steps in (Path("steps"), control):
        shutil.copytree(out / "results" / steps, fresh / "results" / steps)
        for step in (fresh / "results" / steps).glob("*-s1-*.json"):
            step.unlink()  # the second seed is still to run
    config = fresh / "tiny.toml"
    config.write_text(config_path.read_text().replace(f'out_dir = "{out}"', f'out_dir = "{fresh}"'))
    argv = ["paper", "--config", str(config), "--table", "table1", "--partial", "--no-progress"]
    assert nmp_train(argv) == 0
    record = json.loads((fresh / "results" / "table1" / "results.json").read_text())
    assert not record["complete"] and sorted(record["missing_steps"]) == [
        "geometric-nmp-s1-straight",
        "lss-nmp-s1-straight",
        "tiny-capacity-control: geometric-nmp-s1-straight",
        "tiny-capacity-control: lss-nmp-s1-straight",
    ]
    assert set(record["results"]["straight"]["lss"]["exact"]) == {"0"}
    assert "Partial table" in (fresh / "results" / "table1" / "results.md").read_text()
    assert not (fresh / "runs").exists() and not (fresh / "ship").exists()


def test_status_names_the_steps_still_to_run_and_writes_nothing(tiny, tmp_path, capsys) -> None:
    config_path, out = tiny
    assert all(s["current"] and not s["missing_steps"] for s in table_status(load_config(config_path)).values())
    fresh = tmp_path / "status"
    shutil.copytree(out / "results", fresh / "results")
    (fresh / "results" / "steps" / "lss-nmp-s1-straight.json").unlink()
    config = fresh / "tiny.toml"
    config.write_text(config_path.read_text().replace(f'out_dir = "{out}"', f'out_dir = "{fresh}"'))
    before = {p: p.read_bytes() for p in (fresh / "results").rglob("*") if p.is_file()}
    assert nmp_train(["status", "--config", str(config)]) == 0
    lines = {line.split()[0]: line.split(maxsplit=1)[1] for line in capsys.readouterr().out.splitlines()[1:]}
    assert set(lines) == set(TABLES)
    # no table is current (another out_dir is another config); those made of that step name it
    for table in ("table1", "table4"):
        assert lines[table] == "steps to run (1): lss-nmp-s1-straight"
    assert lines["table6"] == "every step made: to write"  # its steps are seed 0's
    assert {p: p.read_bytes() for p in (fresh / "results").rglob("*") if p.is_file()} == before
    assert not (fresh / "runs").exists()  # only the pipelines' logs are written, beside the runs


def test_status_names_a_missing_rows_validation_steps_too(tiny, tmp_path, capsys) -> None:
    """A Table 7 row missing its test-area step still names its validation steps (they are made with it)."""
    config_path, out = tiny
    fresh = tmp_path / "status"
    shutil.copytree(out / "results", fresh / "results")
    steps = fresh / "results" / "variants" / "res-1.2" / "steps"
    for name in ("geometric-nmp-s0-straight", "geometric-nmp-s0-second"):
        (steps / f"{name}.json").unlink()
    config = fresh / "tiny.toml"
    config.write_text(config_path.read_text().replace(f'out_dir = "{out}"', f'out_dir = "{fresh}"'))
    assert nmp_train(["status", "--config", str(config), "--table", "table7"]) == 0
    line = capsys.readouterr().out.splitlines()[1]
    assert "tiny-res-1.2: geometric-nmp-s0-straight" in line and "tiny-res-1.2: geometric-nmp-s0-second" in line


def test_a_table7_variant_that_names_fewer_seeds_asks_for_those_alone(tiny, tmp_path, capsys) -> None:
    """``seeds = [0]`` on a Table 7 variant: its other seeds' steps are not asked for (status names none), the main's
    are; without it they are."""
    config_path, out = tiny
    fresh = tmp_path / "status"
    shutil.copytree(out / "results", fresh / "results")
    steps = fresh / "results" / "variants" / "res-1.2" / "steps"
    gone = sorted(p.stem for p in steps.glob("geometric-nmp-s1-*.json"))
    assert gone  # the test-area step and a validation step of seed 1
    for name in gone:
        (steps / f"{name}.json").unlink()
    text = config_path.read_text().replace(f'out_dir = "{out}"', f'out_dir = "{fresh}"')
    config = _written(fresh / "tiny.toml", text)
    assert nmp_train(["status", "--config", str(config), "--table", "table7"]) == 0
    line = capsys.readouterr().out.splitlines()[1]
    assert all(f"tiny-res-1.2: {name}" in line for name in gone)
    one_seed = 'name = "res-1.2"\ntable = "table7"\nseeds = [0]'
    config = _written(fresh / "tiny.toml", text.replace('name = "res-1.2"\ntable = "table7"', one_seed))
    assert nmp_train(["status", "--config", str(config), "--table", "table7"]) == 0
    line = capsys.readouterr().out.splitlines()[1]
    assert "tiny-res-1.2" not in line


def test_the_change_table_scores_stale_and_fresh_priors_on_the_changed_cells(tiny) -> None:
    _, out = tiny
    record = json.loads((out / "results" / "change" / "results.json").read_text())
    per_base = record["results"]["changing"]
    assert list(per_base) == ["geometric", "geometric (stale-prior)", "lss"]  # the variant beside its base
    for res in per_base.values():
        assert res["changes"] and all(c["kind"] == "road-works" for c in res["changes"])
        rows = res["by_kind"]["all"]
        assert set(rows) == {"0", "1"}  # traversals 1 and 2 of 0..2 drive the changed road
        for row in rows.values():
            assert set(row) == {"baseline", "nmp", "nmp_fresh"}
            assert all(r["cells"] > 0 and 0 <= r["agreement"] <= 100 and r["frames"] > 0 for r in row.values())
        # On the first drive after the change the stale prior holds the drive before it, the fresh one does not.
        first = rows["0"]
        assert first["nmp"]["prior_coverage"] > first["nmp_fresh"]["prior_coverage"]
        assert "prior_coverage" not in first["baseline"]
        assert res["by_kind"]["road-works"] == rows  # one kind: the pooled rows are its rows
        assert {"baseline", "nmp", "nmp_no_prior"} <= set(res["static"]) and res["static"]["data"] == "straight"
    table1 = json.loads((out / "results" / "table1" / "results.json").read_text())
    exact = table1["results"]["straight"]["geometric"]["exact"]["0"]["methods"]  # seed 0
    assert per_base["geometric"]["static"]["nmp"] == exact["nmp"]["miou"]  # the main runs: Table 1's own step
    text = (out / "results" / "change" / "results.md").read_text()
    assert "By kind, first drive after the change" in text and "geometric (stale-prior)" in text
    assert any("stale" in t for t in record["targets"])


def test_table2_scores_vector_ap_of_the_baseline_and_nmp(tiny) -> None:
    _, out = tiny
    record = json.loads((out / "results" / "table2" / "results.json").read_text())
    for base, res in record["results"]["straight"].items():
        assert set(res["ap"]) == {"baseline", "nmp"}, base
        for rows in res["ap"].values():
            assert set(rows) == {"divider", "crossing", "boundary", "mAP"}
            assert all(set(r) == {"0.5", "1.0", "1.5", "mean"} for r in rows.values())
        assert res["frames"] > 0 and res["gain"] is not None
    assert "Table 2" in (out / "results" / "table2" / "results.md").read_text()


def test_table7_sets_resolutions_against_storage_and_uplink(tiny) -> None:
    _, out = tiny
    rows = json.loads((out / "results" / "table7" / "results.json").read_text())["results"]
    assert set(rows) == {"main", "tiny-res-1.2"}
    main, coarse = rows["main"], rows["tiny-res-1.2"]
    assert (main["resolution_m"], coarse["resolution_m"]) == (0.6, 1.2)
    for r in rows.values():
        assert {"baseline", "nmp"} <= set(r["exact"]["methods"])
        st = r["storage"]
        assert st["tiles"] > 0 and st["mapped_km2"] > 0 and st["km_driven"] > 0 and st["uplink_mb"] > 0
    # The same road mapped with cells 4× larger: about a quarter of the bytes per km² (float16 + zstd).
    assert coarse["storage"]["stored_mb_per_km2"] < 0.5 * main["storage"]["stored_mb_per_km2"]
    assert (out / "variants" / "res-1.2" / "runs").is_dir()  # its own stage 1 and stage 2
    for r in rows.values():  # mIoU of every stage-2 seed, not only the first
        assert set(r["by_seed"]) == {"0", "1"} and r["by_seed"]["0"]["nmp"] == r["exact"]["methods"]["nmp"]["miou"]
        # ... and on the validation set (the second map's test areas), where the choice is made
        assert set(r["validation"]) == {"second"} and set(r["validation"]["second"]) == {"0", "1"}
    step = json.loads((out / "results" / "steps" / "geometric-nmp-s0-second.json").read_text())
    assert step["key"]["data"]["areas"] == "test"


def test_table8_scores_both_splits_on_the_same_frames(tiny) -> None:
    _, out = tiny
    naive = json.loads((out / "data-naive" / "splits.json").read_text())
    geo = json.loads((out / "data" / "splits.json").read_text())
    assert naive["kind"] == "naive" and geo["kind"] == "geography"
    shared = set(naive["train"]) & (set(geo["test"]) | set(geo["test_prior"]))
    assert shared and all("-t01" in s for s in shared)  # a test area's odd traversal trains in the naive split
    assert set(naive["test"]) == {s for s in geo["test"] if "-t02" in s}
    rows = json.loads((out / "results" / "table8" / "results.json").read_text())["results"]["straight-naive"]
    for split in ("geography", "naive"):
        assert {"baseline", "nmp"} <= set(rows[split]["methods"])
    assert rows["geography"]["scored_frames"] == rows["naive"]["scored_frames"] > 0


def test_table3_compares_ranges_by_distance_band(tiny) -> None:
    _, out = tiny
    rows = json.loads((out / "results" / "table3" / "results.json").read_text())["results"]
    assert set(rows) == {"main", "tiny-range-102x51"}
    assert rows["main"]["range_m"] == [60.0, 30.0] and rows["tiny-range-102x51"]["range_m"] == [102.0, 51.0]
    assert set(rows["main"]["exact"]["by_band"]) == {"0-30"}  # |x| ≤ 30 m: the first band only
    far = rows["tiny-range-102x51"]["exact"]
    assert set(far["by_band"]) == {"0-30", "30-50"} and {"baseline", "nmp"} <= set(far["by_band"]["30-50"])
    assert far["by_band_prior"] == {}  # 3 traversals: none has 5 earlier ones
    scene = json.loads(next((out / "data-range-102x51" / "scenes").glob("*/scene.json")).read_text())
    assert scene["bev_x_range"] == [-51.0, 51.0]  # the variant's own data, GT at its range


def test_a_model_on_data_of_another_range_is_refused(tiny) -> None:
    from nmp.contract.geometry import BevSpec
    from nmp.training.data import SimDataset

    _, out = tiny
    with pytest.raises(ValueError, match="render the data at the model's range"):
        SimDataset(out / "data").check_gt_grid(BevSpec((-51.0, 51.0), (-25.5, 25.5), 0.15))
    SimDataset(out / "data").check_gt_grid(BevSpec().scaled(2))  # its own grid passes


def test_a_committed_stage1_is_carried_to_a_fresh_machine_not_trained_again(tiny, tmp_path, monkeypatch) -> None:
    """Each finished stage 1 lands in results/runs/ (committed); a fresh clone with steps still to run trains
    only their stage 2, from it."""
    config_path, out = tiny
    for base in ("geometric", "lss"):
        carried = out / "results" / "runs" / f"{base}-stage1"
        assert (carried / "model.pt").read_bytes() == (out / "runs" / f"{base}-stage1" / "model.pt").read_bytes()
    config = _clone_with_seed1_to_run(config_path, out, out, tmp_path / "fresh")
    trained = _trained(monkeypatch)
    argv = ["paper", "--config", str(config), "--table", "table1", "--base", "geometric", "--no-progress"]
    assert nmp_train(argv) == 0
    assert trained == {"geometric-stage2-baseline-s1", "geometric-stage2-nmp-s1"}
    restored = config.parent / "runs" / "geometric-stage1" / "model.pt"
    assert restored.read_bytes() == (out / "runs" / "geometric-stage1" / "model.pt").read_bytes()


def test_nmp_train_carry_commits_every_run_and_a_fresh_machine_trains_none_again(tiny, tmp_path, monkeypatch) -> None:
    config_path, out = tiny
    machine, fresh = tmp_path / "machine", tmp_path / "fresh"
    for part in ("runs", "variants", "results"):  # a copy of the machine that trained, to carry from
        shutil.copytree(out / part, machine / part, symlinks=True)
    config = machine / "tiny.toml"
    config.write_text(config_path.read_text().replace(f'out_dir = "{out}"', f'out_dir = "{machine}"'))
    assert nmp_train(["carry", "--config", str(config), "--variant", "nope"]) == 2
    assert nmp_train(["carry", "--config", str(config), "--variant", "range-102x51"]) == 0
    carried = {p.name for p in (machine / "results" / "runs").iterdir()}
    assert {"geometric-stage2-nmp-s1", "lss-stage2-baseline-s1", "geometric-stage1"} <= carried
    assert (machine / "results" / "variants" / "range-102x51" / "runs" / "geometric-stage2").is_dir()
    control = machine / "results" / "variants" / "capacity-control" / "runs"  # Table 1's control, never named
    assert (control / "geometric-stage2-nmp-s1" / "model.pt").is_file()
    trained = _trained(monkeypatch)
    argv = ["paper", "--config", str(_clone_with_seed1_to_run(config, machine, out, fresh)), "--table", "table1"]
    argv.append("--no-progress")
    assert nmp_train(argv) == 0
    assert trained == set()  # evaluated again from the carried runs, trained none

    def numbers(results: Path) -> str:  # the step's metrics (NaN where a class is absent), less its wall time
        levels = json.loads((results / "steps" / "geometric-nmp-s1-straight.json").read_text())["levels"]
        return json.dumps({lv: {k: v for k, v in r.items() if k != "seconds"} for lv, r in levels.items()})

    assert numbers(fresh / "results") == numbers(machine / "results")


def _clone_with_seed1_to_run(config: Path, machine: Path, out: Path, fresh: Path) -> Path:
    """A fresh clone of ``machine``'s committed results in ``fresh``, with the geometric seed-1 steps (the capacity
    control's too) still to run and no ship_dir; its config."""
    shutil.copytree(machine / "results", fresh / "results")
    for steps in (fresh / "results" / "steps", fresh / "results" / "variants" / "capacity-control" / "steps"):
        for step in steps.glob("geometric-nmp-s1-*.json"):
            step.unlink()
    text = config.read_text().replace(f'out_dir = "{machine}"', f'out_dir = "{fresh}"')
    (fresh / "tiny.toml").write_text(text.replace(f'ship_dir = "{out / "ship"}"', ""))
    return fresh / "tiny.toml"


def _trained(monkeypatch) -> set[str]:
    """The run folders that train an epoch from now on."""
    trained: set[str] = set()
    end_epoch = Run.end_epoch

    def recorded(self, *args, **kwargs):
        trained.add(self.folder.name)
        end_epoch(self, *args, **kwargs)

    monkeypatch.setattr(Run, "end_epoch", recorded)
    return trained


def _files(*roots: Path) -> dict[Path, tuple[int, bytes]]:
    """Every file under ``roots`` (or the file itself): its mtime and contents."""
    paths = [p for root in roots for p in ([root] if root.is_file() else root.rglob("*")) if p.is_file()]
    return {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in paths}


def test_make_paper_writes_under_its_results_dir_only(tiny, tmp_path) -> None:
    """Table 1 made again (where checkpoints used to be shipped) changes nothing in the product: neither the
    repository's README and checkpoints nor the config's ship_dir; only its results and the log beside its runs."""
    config_path, out = tiny
    fresh = tmp_path / "fresh"
    for part in ("runs", "results"):
        shutil.copytree(out / part, fresh / part, symlinks=True)
    (fresh / "results" / "table1" / "results.json").unlink()
    ship = tmp_path / "ship"
    ship.mkdir()
    (ship / "nmp.pt").write_bytes(b"released earlier")
    text = config_path.read_text().replace(f'out_dir = "{out}"', f'out_dir = "{fresh}"')
    config = tmp_path / "tiny.toml"
    config.write_text(text.replace(f'ship_dir = "{out / "ship"}"', f'ship_dir = "{ship}"'))
    product = (REPO / "README.md", REPO / "model" / "checkpoints")
    before, product_before = _files(tmp_path), _files(*product)
    assert nmp_train(["paper", "--config", str(config), "--table", "table1", "--no-progress"]) == 0
    after = _files(tmp_path)
    assert _files(*product) == product_before
    changed = {p for p in after if before.get(p) != after[p]} | set(before) - set(after)
    assert fresh / "results" / "table1" / "results.json" in changed  # the table was made again
    logs = {fresh / "pipeline.log", fresh / "variants" / "capacity-control" / "pipeline.log"}  # beside the runs
    assert {p for p in changed if not p.is_relative_to(fresh / "results")} == logs


def test_release_writes_the_checkpoints_and_their_model_card(tiny, tmp_path) -> None:
    config_path, out = tiny
    ship = tmp_path / "ship"
    config = tmp_path / "tiny.toml"
    config.write_text(config_path.read_text().replace(f'ship_dir = "{out / "ship"}"', f'ship_dir = "{ship}"'))
    assert nmp_train(["release", "--config", str(config)]) == 0
    assert sorted(p.name for p in ship.iterdir()) == ["MODEL_CARD.md", "geo-base.pt", "geo-baseline.pt", "nmp.pt"]
    assert (ship / "nmp.pt").read_bytes() == (out / "runs" / "geometric-stage2" / "model.pt").read_bytes()
    assert (ship / "geo-base.pt").read_bytes() == (out / "runs" / "geometric-stage1" / "model.pt").read_bytes()
    card = (ship / "MODEL_CARD.md").read_text()
    assert "| straight | geometric | +NMP |" in card
    released = load_config(config)  # the card names every dataset trained on, and the fusion its preset switches on
    assert all(f"`{d.path}`" in card for d in (released.data, *released.train_also))
    assert f"fusion `{released.model.nmp_preset}` ({PRESET_LABEL[released.model.nmp_preset]}" in card
    made_at = json.loads((out / "results" / "table1" / "results.json").read_text())["commit"][:7]
    pinned = f"git show {made_at}:{released.results_dir}/table1/results.md"
    assert pinned in card and card.count("table1/results.md") == card.count(pinned)  # each link names its commit
    # the outage (prior empty all drive) and the first drive over an unmapped road are two lines, not one
    assert "When the prior reads empty for the whole drive" in card and "On a first drive over an unmapped road" in card
    # A config whose Table 1 is not made yet releases nothing
    fresh = tmp_path / "fresh"
    config.write_text(config.read_text().replace(f'out_dir = "{out}"', f'out_dir = "{fresh}"'))
    shutil.rmtree(ship)
    assert nmp_train(["release", "--config", str(config)]) == 2
    assert not ship.exists()


def test_the_confidence_model_trains_on_its_baseline_and_is_that_baseline_without_a_prior(tiny, tmp_path) -> None:
    """Stage 2 with the evidence channel, through the real training and evaluation code: the matched baseline of the
    same seed is trained first and its decoder taken, so "+NMP with no prior" scores exactly what the baseline does."""
    config_path, out = tiny
    text = config_path.read_text().replace(f'out_dir = "{out}"', f'out_dir = "{tmp_path}"')
    text = text.replace("empty_state = true", "empty_state = true\nconfidence = true\nprior_gate = true")
    config = load_config(_written(tmp_path / "confidence.toml", text))
    (tmp_path / "runs").mkdir()
    shutil.copytree(out / "runs" / "geometric-stage1", tmp_path / "runs" / "geometric-stage1")  # the same stage 1
    model_path = train_stage2(config, config.base("geometric"), progress=False)
    model = load_checkpoint(model_path).model
    baseline = load_checkpoint(tmp_path / "runs" / "geometric-stage2-baseline-s0" / "model.pt").model
    for a, b in zip(model.base_decoder.state_dict().values(), baseline.decoder.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    with torch.no_grad():
        current = torch.randn(2, *model.feature_shape, generator=torch.Generator().manual_seed(0))
        assert torch.equal(model.eval().step(current).logits, baseline.eval().step(current).logits)
    argv = ["--data", str(out / "data"), "--out", str(tmp_path / "eval"), "--cache", str(tmp_path / "cache")]
    argv += ["--stage1", str(tmp_path / "runs" / "geometric-stage1" / "model.pt")]
    argv += ["--baseline", str(tmp_path / "runs" / "geometric-stage2-baseline-s0" / "model.pt")]
    argv += ["--nmp", str(model_path), "--no-progress"]
    assert nmp_eval(argv) == 0
    exact = json.loads((tmp_path / "eval" / "metrics.json").read_text())["levels"]["exact"]
    assert exact["methods"]["nmp_no_prior"] == exact["methods"]["baseline"]


def _written(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_table6_chooses_the_fusion_on_the_validation_set(tiny) -> None:
    from nmp.training.tables.table6 import table6_choice

    _, out = tiny
    record = json.loads((out / "results" / "table6" / "results.json").read_text())
    for per_preset in record["results"].values():
        assert set(per_preset) == {"moving_average", "nmp"}
        assert all(set(r["validation"]) == {"second"} for r in per_preset.values())  # [[train_also]]'s held-out areas
    assert table6_choice(record) in {"moving_average", "nmp"}
    assert "the choice, on the validation sets" in (out / "results" / "table6" / "results.md").read_text()


def test_the_epochs_table_scores_the_main_run_on_the_validation_set(tiny) -> None:
    from nmp.training.tables.epochs import epochs_choice

    _, out = tiny
    record = json.loads((out / "results" / "epochs" / "results.json").read_text())
    assert list(record["results"]) == ["main"] and set(record["results"]["main"]["validation"]) == {"second"}
    assert epochs_choice(record) == "main"


def test_a_capacity_control_of_the_confidence_blend_builds_on_the_shared_baseline(tiny, tmp_path) -> None:
    """The control (prior_dropout 1) shares the main matched baseline, made with prior_dropout 0.25: the blend's
    stage 2 builds on that run, where re-checking it against the control's own settings refused to start."""
    config_path, out = tiny
    copy = tmp_path / "out"  # the runs, on the fixture's data
    shutil.copytree(out, copy, symlinks=True, ignore=shutil.ignore_patterns("data", "changing", "second"))
    text = config_path.read_text().replace(f'out_dir = "{out}"', f'out_dir = "{copy}"')
    config = tmp_path / "tiny-confidence.toml"
    config.write_text(text.replace("empty_state = true", "empty_state = true\nconfidence = true"))
    cfg = load_config(config)
    control = pipeline.Pipeline(cfg, progress=False).capacity_control()
    base = control.config.base("geometric")
    seed = cfg.paper.seeds[0]
    shutil.rmtree(control.config.run_dir("geometric", stage2_name(control.config, cfg.model.nmp_preset, seed)))
    assert control.stage2(base, cfg.model.nmp_preset, seed).is_file()
    shared = control.config.run_dir("geometric", stage2_name(control.config, "baseline", seed))
    assert shared.is_symlink()
    assert shared.resolve() == cfg.run_dir("geometric", stage2_name(cfg, "baseline", seed)).resolve()
