"""The tables as files: ``results.json`` (with commit and digests), ``results.md``, PNG plots; the summary and the
model card.

Every number printed here is read from the record that :mod:`training.pipeline` measured.  Each table's own page,
targets and plots are in its module (``training/tables/``); here are the helpers they share, the files they are
written to, the summary of the headline tables and the model card of the released checkpoints.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib
import numpy as np

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402

from nmp.contract.scene import CLASSES  # noqa: E402

if TYPE_CHECKING:
    from nmp.training.tables import Table

__all__ = [
    "LABEL",
    "METRICS",
    "NO_PRIOR_MARGIN",
    "NO_PRIOR_SEED_MARGIN",
    "NO_PRIOR_TARGET",
    "PRESET_LABEL",
    "bar_chart",
    "evaluation_markdown",
    "first_of",
    "fmt",
    "header",
    "mean_std",
    "ms",
    "no_prior_gap",
    "no_prior_gaps",
    "no_prior_met",
    "paper_summary",
    "save",
    "seed_values",
    "timings",
    "write_model_card",
    "write_table",
]

LABEL = {
    "base": "base (stage 1)",
    "baseline": "matched baseline",
    "nmp": "+NMP",
    "nmp_intra": "+NMP intra-trip",
    "nmp_no_prior": "+NMP, no prior",
    "capacity_control": "capacity-matched control (+NMP trained and run with no prior)",
}
METRICS = [*(f"iou_{c}" for c in CLASSES), "miou"]
# The no-prior control: +NMP without a prior ≥ matched baseline − 0.2 mIoU over the seeds, and every seed − 0.5
NO_PRIOR_MARGIN, NO_PRIOR_SEED_MARGIN = 0.2, 0.5
NO_PRIOR_TARGET = f"target: mean ≥ −{NO_PRIOR_MARGIN:g}, every seed ≥ −{NO_PRIOR_SEED_MARGIN:g}"


def no_prior_met(gaps: list[float]) -> bool:
    """Whether the no-prior control's gaps (one per seed) meet :data:`NO_PRIOR_TARGET`."""
    return bool(gaps) and mean_std(gaps)[0] >= -NO_PRIOR_MARGIN and min(gaps) >= -NO_PRIOR_SEED_MARGIN


def mean_std(values: list[float | None]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for one value; NaN for none)."""
    arr = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=np.float64)
    if arr.size == 0:
        return float("nan"), float("nan")
    return float(arr.mean()), float(arr.std(ddof=1)) if arr.size > 1 else 0.0


def fmt(v: float | None) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"


def ms(values: list[float | None]) -> str:
    m, s = mean_std(values)
    if math.isnan(m):
        return "–"
    return f"{m:.2f}" if len(values) == 1 else f"{m:.2f} ± {s:.2f}"


def seed_values(per_seed: dict[str, Any], method: str, metric: str = "miou", group: str = "methods") -> list:
    return [r[group].get(method, {}).get(metric) for r in per_seed.values()]


def no_prior_gaps(per_seed: dict[str, Any]) -> list[float]:
    """The no-prior control: +NMP without a prior minus the matched baseline (mIoU), one per seed."""
    return [r["no_prior_vs_baseline"]["miou"] for r in per_seed.values()]


def no_prior_gap(per_seed: dict[str, Any]) -> float:
    """:func:`no_prior_gaps`, mean over the seeds."""
    return mean_std(no_prior_gaps(per_seed))[0]


def header(record: dict[str, Any], title: str) -> list[str]:
    lines = [
        f"# {title}",
        "",
        f"Made by `{record['command']}` at commit `{record['commit']}` (config `{record['config']}` digest "
        f"`{record['config_digest']}`, code digest `{record['code_digest']}`, table digest `{record['digest']}`), "
        f"{record['threads']} threads, {record['seconds'] / 60:.1f} min. Stage-2 seeds: {record['seeds']} "
        "(mean ± sample std where there are several). IoU in %, 0.15 m raster, summed over the scored frames; "
        "prior starting empty, frames replayed in time order.",
        "",
    ]
    if not record.get("complete", True):
        missing = ", ".join(f"`{m}`" for m in record["missing_steps"])
        lines += [
            f"> **Partial table** (`--partial`): made from the evaluation steps there were; still to run: {missing}. "
            "Means and deviations below are over the seeds present.",
            "",
        ]
    return lines


def first_of(results: dict[str, Any]) -> dict[str, Any]:
    return next(iter(results.values()))


# ---- shared by the tables' pages (training/tables/) ----------------------------------------------------


def bar_chart(record: dict[str, Any], methods: dict[str, str], title: str, path: Path) -> Path:
    """mIoU per base model and method at exact poses, one panel per dataset; error bars: std over seeds."""
    datasets = list(record["results"])
    bases = list(dict.fromkeys(b for d in datasets for b in record["results"][d]))
    fig, axes = plt.subplots(1, len(datasets), figsize=(4.2 * len(datasets), 3.8), squeeze=False, sharey=True)
    width = 0.8 / len(methods)
    for ax, data in zip(axes[0], datasets):
        for j, (method, label) in enumerate(methods.items()):
            per_base = record["results"][data]
            stats = [
                mean_std(seed_values(per_base[b]["exact"], method)) if b in per_base else (0.0, 0.0) for b in bases
            ]
            xs = [i + j * width for i in range(len(bases))]
            ax.bar(xs, [m for m, _ in stats], width, yerr=[s for _, s in stats], capsize=3, label=label)
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(bases))], bases)
        ax.set_title(data)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("mIoU (%)")
    axes[0][0].legend(fontsize=7, loc="lower left")
    fig.suptitle(title)
    fig.tight_layout()
    return save(fig, path)


PRESET_LABEL = {
    "moving_average": "MA",
    "c2p": "C2P",
    "c2p_pe": "C2P + local PE",
    "gru": "GRU",
    "c2p_gru": "C2P + GRU",
    "nmp": "C2P + local PE + GRU",
}


def save(fig: plt.Figure, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def timings(record: dict[str, Any]) -> str:
    rows = [f"| {k} | {v:.0f} |" for k, v in record["timings"].items()]
    return "\n".join(
        [
            "## Timings (wall clock, seconds; steps already done are not counted)",
            "",
            "| step | s |",
            "|---|---|",
            *rows,
            "",
        ]
    )


def write_table(table: Table, record: dict[str, Any], folder: Path) -> list[Path]:
    """``results.json`` (the record), ``results.md`` and the plots of one table.

    Also how a current table follows newer report code: a file is written only when its text changed.
    """
    folder.mkdir(parents=True, exist_ok=True)
    markdown, targets = table.markdown(record)
    record["targets"] = targets
    for name, text in (("results.json", json.dumps(record, indent=1, allow_nan=True)), ("results.md", markdown)):
        path = folder / name
        if not path.is_file() or path.read_text() != text:
            path.write_text(text)
    return [folder / "results.json", folder / "results.md", *table.plots(record, folder)]


# ---- the summary of the headline tables (results_dir/summary.md) ----------------------------------------

_DATA_LABEL = {"city0": "test areas", "city1-heldout": "held-out city", "berlin": "Berlin import, real roads"}


def paper_summary(records: dict[str, dict[str, Any]]) -> str:
    """The headline tables (means ± std over seeds, exact poses) and every target line, from the table records."""
    t1 = records["table1"]
    seeds = t1["seeds"]
    lines = [
        f"Made at commit `{t1['commit'][:12]}` (config `{t1['config']}` digest `{t1['config_digest']}`, code digest "
        f"`{t1['code_digest']}`); stage-2 seeds {seeds}, mean ± std; exact poses; mIoU (%) on the 0.15 m raster."
        + ("" if t1.get("complete", True) else " **Partial**: " + ", ".join(t1["missing_steps"]) + " still to run."),
        "",
        "| data | base model | base (stage 1) | matched baseline | +NMP | gain | +NMP, no prior | +NMP intra-trip |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for data, per_base in t1["results"].items():
        for base, levels in per_base.items():
            per_seed = levels["exact"]
            cells = [ms(seed_values(per_seed, m)) for m in ("base", "baseline", "nmp")]
            cells.append(f"**{ms([r['gain']['miou'] for r in per_seed.values()])}**")
            cells += [ms(seed_values(per_seed, m)) for m in ("nmp_no_prior", "nmp_intra")]
            lines.append(f"| {_DATA_LABEL.get(data, data)} | {base} | " + " | ".join(cells) + " |")
    lines += ["", "Targets (means over the seeds):", ""]
    lines += [*t1.get("targets", []), *records.get("table4", {}).get("targets", [])]
    t6 = records.get("table6")
    if t6:
        datasets = list(t6["results"])
        lines += [
            "",
            f"Fusion ablation (Table 6), {t6['config']} seed {seeds[0]}, same budget each; gain in mIoU over the "
            "matched baseline:",
            "",
            "| fusion | " + " | ".join(_DATA_LABEL.get(d, d) for d in datasets) + " |",
            "|---|" + "---|" * len(datasets),
        ]
        for preset in first_of(t6["results"]):
            cells = [f"{t6['results'][d][preset]['gain']['miou']:+.2f}" for d in datasets if preset in t6["results"][d]]
            lines.append(f"| {PRESET_LABEL.get(preset, preset)} | " + " | ".join(cells) + " |")
        lines += ["", *t6.get("targets", [])]
    return "\n".join(lines) + "\n"


def evaluation_markdown(results: dict[str, dict[str, Any]], title: str) -> str:
    """One evaluation (``{level: results}`` of :func:`training.evaluate.evaluate_models`) as a Markdown table."""
    lines = [f"# {title}", "", "| pose error | method | " + " | ".join(CLASSES) + " | mIoU |"]
    lines.append("|---|---|" + "---|" * (len(CLASSES) + 1))
    for level, r in results.items():
        for method, s in r["methods"].items():
            lines.append(f"| {level} | {LABEL[method]} | " + " | ".join(fmt(s[m]) for m in METRICS) + " |")
        lines.append(f"| {level} | gain over matched baseline | | | | **{r['gain']['miou']:+.2f}** |")
    return "\n".join(lines) + "\n"


def _no_prior_limitation(table1: dict[str, Any]) -> list[str]:
    """Where no prior is read: +NMP against its matched baseline over Table 1's rows, the outage and the first drive.

    The no-prior control empties the prior for the whole drive (the tile service out); a first drive over an
    unmapped road still fills the prior from its own frames, so it is told apart (``first_drive_vs_baseline``).
    """

    rows = {
        f"{data} {base}": levels["exact"]
        for data, per_base in table1["results"].items()
        for base, levels in per_base.items()
    }
    gaps = {name: no_prior_gap(per_seed) for name, per_seed in rows.items()}
    if not gaps:
        return []
    lo, hi = min(gaps.values()), max(gaps.values())
    where = "When the prior reads empty for the whole drive (the tile service out),"
    if all(no_prior_met(no_prior_gaps(per_seed)) for per_seed in rows.values()):
        lines = [f"- {where} +NMP is {lo:+.2f} to {hi:+.2f} mIoU against its matched baseline ({NO_PRIOR_TARGET})."]
    else:
        worst = min(gaps, key=gaps.get)
        lines = [
            f"- {where} +NMP is {lo:+.2f} to {hi:+.2f} mIoU against its matched baseline (mean over the seeds, "
            f"Table 1; worst: {worst}): there the `*-baseline.pt` of the same base sees slightly better."
        ]
    first = [
        mean_std([(r.get("first_drive_vs_baseline") or {}).get("miou") for r in s.values()])[0] for s in rows.values()
    ]
    first = [v for v in first if not math.isnan(v)]
    if first:
        lines.append(
            f"- On a first drive over an unmapped road (the prior holding only that drive's own frames) +NMP is "
            f"{min(first):+.2f} to {max(first):+.2f} mIoU against its matched baseline."
        )
    return lines


def _fusion(model: Any) -> str:
    """The fusion a preset switches on, in the paper's words (the C2P details only where it attends)."""
    label = PRESET_LABEL.get(model.nmp_preset, model.nmp_preset)
    if "C2P" not in label:
        return label
    return f"{label}; C2P {model.c2p_dim}-d, {model.c2p_heads} heads, {model.c2p_window}×{model.c2p_window} windows"


def _dataset(spec: Any) -> str:
    """One training dataset of the card: its path, and the world and render settings it was made with."""
    gen = spec.generate
    if gen is None:
        return f"`{spec.path}`"
    return (
        f"`{spec.path}`: world `{gen.world}`, {gen.areas} areas × {gen.traversals} traversals of "
        f"{gen.scene_seconds:g} s at 2 Hz, images {gen.height}×{gen.width}, "
        f"{gen.test_fraction:.0%} of the areas held out"
    )


def write_model_card(path: Path, *, config: Any, table1: dict[str, Any], shipped: dict[str, str]) -> None:
    """``MODEL_CARD.md`` next to the released checkpoints: what they are, how made, how good, where not to trust."""
    lines = [
        "# Model card: shipped NMP checkpoints",
        "",
        f"Trained by `make paper` (`{table1['command']}`, experiment `{config.name}`) at commit "
        f"`{table1['commit']}` (config digest `{table1['config_digest']}`, code digest `{table1['code_digest']}`). "
        f"The files are the first stage-2 seed ({config.paper.seeds[0]}) of the Table 1 made at that commit "
        f"(`git show {table1['commit'][:7]}:{config.results_dir}/table1/results.md`).",
        "",
        "## Files",
        "",
        "| file | what | load with |",
        "|---|---|---|",
        *(f"| `{name}` | {what} | `model.load_checkpoint(path)` |" for name, what in shipped.items()),
        "",
        "`nmp.pt` is what `model.default_model()` and the client load by default.",
        "",
        "## Architecture",
        "",
        f"BEV {config.model.bev_x_range[1] - config.model.bev_x_range[0]:g} m × "
        f"{config.model.bev_y_range[1] - config.model.bev_y_range[0]:g} m at {config.model.resolution_m} m per cell "
        f"(the prior map's resolution), decoded {config.model.gt_scale}× finer; C = {config.model.channels}; fusion "
        f"`{config.model.nmp_preset}` ({_fusion(config.model)})"
        + ("; a learned 'no prior' state for empty cells" if config.model.empty_state else "")
        + (
            "; each cell's evidence kept with the prior, and the output blended with the matched baseline's own "
            "decoding by trust × evidence (with no prior it is the matched baseline's output)."
            if config.model.confidence and config.model.prior_gate
            else "."
        ),
        "",
        *(f"- `{b.name}`: encoder `{b.encoder}` {json.dumps(b.encoder_kwargs)}" for b in config.bases),
        "",
        "## Training data",
        "",
        "Simulated (`nmp-sim dataset`), mixed weather (clear/rain/night/night-rain), traffic; the train areas of "
        "each (a geography split):",
        "",
        *(f"- {_dataset(d)}" for d in (config.data, *config.train_also)),
        "",
        f"Stage 1: single frames of the train areas, {config.stage1.epochs} epochs. Stage 2 (matched baseline and "
        f"+NMP alike): the encoder frozen, {config.stage2.epochs} epochs over each train area's traversals in time "
        f"order, {config.stage2.current_dropout:.0%} of BEV blocks of the current features dropped, "
        f"{config.stage2.prior_dropout:.0%} of traversals driven without a prior; the prior detached, reset every "
        "epoch.",
        "",
        "## Evaluation",
        "",
        f"All datasets, seeds and localisation error levels: `git show {table1['commit'][:7]}:"
        f"{config.results_dir}/table1/results.md`. Exact poses, first seed:",
        "",
        "| data | base model | method | mIoU |",
        "|---|---|---|---|",
    ]
    seed = str(config.paper.seeds[0])
    for data, per_base in table1["results"].items():
        for base, levels in per_base.items():
            r = levels["exact"][seed]
            for method in ("base", "baseline", "nmp", "nmp_no_prior"):
                lines.append(f"| {data} | {base} | {LABEL[method]} | {fmt(r['methods'][method]['miou'])} |")
    lines += [
        "",
        "## Limitations",
        "",
        *_no_prior_limitation(table1),
        "- Trained and tested on simulated cameras only (procedural and SUMO/OSM road geometry, a ray-cast "
        "renderer). Real images look different; expect a large domain gap.",
        "- Small CPU-sized networks; absolute IoU is not comparable with published nuScenes numbers.",
        "- A neural prior means something only to the model that wrote it: a map layer names its model, and "
        "these files refuse a layer written by another.",
        "",
    ]
    path.write_text("\n".join(lines))
