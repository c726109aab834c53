"""Results as files: ``metrics.json``, a Markdown table (paper Table 1 layout), PNG plots, the model card."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from contract.scene import CLASSES  # noqa: E402

__all__ = ["markdown_table", "plot_results", "write_model_card", "write_results"]

_LABEL = {"baseline": "baseline", "nmp": "+NMP", "nmp_empty_prior": "+NMP, empty prior (control)"}


def _fmt(v: float | None) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"


def markdown_table(results: dict[str, Any]) -> str:
    """Per dataset: per-class IoU and mIoU of every method per base model, and the gain of +NMP."""
    lines = [f"# Results: {results['experiment']}", ""]
    for data, per_base in results["datasets"].items():
        first = next(iter(per_base.values()))
        lines += [
            f"## {data} ({first['areas']} areas of `{first['map_id']}`, {first['scored_frames']} scored frames, "
            f"{first['replayed_frames']} replayed in time order, prior starting empty)",
            "",
            "| base model | method | " + " | ".join(CLASSES) + " | mIoU |",
            "|---|---|" + "---|" * (len(CLASSES) + 1),
        ]
        for base, r in per_base.items():
            for method, s in r["methods"].items():
                cells = [_fmt(s[f"iou_{c}"]) for c in CLASSES] + [_fmt(s["miou"])]
                lines.append(f"| {base} | {_LABEL.get(method, method)} | " + " | ".join(cells) + " |")
            g = r["gain"]
            cells = [f"{g[f'iou_{c}']:+.2f}" for c in CLASSES] + [f"**{g['miou']:+.2f}**"]
            lines.append(f"| {base} | gain of +NMP | " + " | ".join(cells) + " |")
        lines += ["", "mIoU by the number of earlier traversals of the area (all replayed frames):", ""]
        ks = sorted({int(k) for r in per_base.values() for k in r["by_traversals"]})
        lines += ["| base model | method | " + " | ".join(str(k) for k in ks) + " |", "|---|---|" + "---|" * len(ks)]
        for base, r in per_base.items():
            for method in ("baseline", "nmp"):
                row = [_fmt(r["by_traversals"].get(str(k), {}).get(method, {}).get("miou")) for k in ks]
                lines.append(f"| {base} | {_LABEL[method]} | " + " | ".join(row) + " |")
            cov = [_fmt(100 * r["by_traversals"].get(str(k), {}).get("prior_coverage", float("nan"))) for k in ks]
            lines.append(f"| {base} | prior coverage % | " + " | ".join(cov) + " |")
        controlled = {b: r["by_prior_traversals"] for b, r in per_base.items() if r.get("by_prior_traversals")}
        if controlled:
            ks = sorted({int(k) for c in controlled.values() for k in c if k.isdigit()})
            lines += [
                "",
                "Controlled (C2): each test area's last traversal, scored after replaying its first k traversals "
                "into an empty prior (same frames for every k):",
                "",
                "| base model | method | " + " | ".join(f"k={k}" for k in ks) + " |",
                "|---|---|" + "---|" * len(ks),
            ]
            for base, c in controlled.items():
                lines.append(
                    f"| {base} | +NMP | "
                    + " | ".join(_fmt(c.get(str(k), {}).get("nmp", {}).get("miou")) for k in ks)
                    + " |"
                )
                if "baseline" in c:
                    lines.append(
                        f"| {base} | baseline (no prior) | "
                        + " | ".join([_fmt(c["baseline"]["miou"])] * len(ks))
                        + " |"
                    )
        lines += ["", "mIoU by weather and by range (scored frames):", ""]
        lines += ["| base model | group | baseline | +NMP | gain |", "|---|---|---|---|---|"]
        for base, r in per_base.items():
            for kind in ("by_weather", "by_range"):
                for group, row in r[kind].items():
                    if not isinstance(row, dict):
                        continue
                    b, n = row["baseline"]["miou"], row["nmp"]["miou"]
                    lines.append(
                        f"| {base} | {kind[3:]} {group} ({row['baseline']['frames']} frames) | {_fmt(b)} | {_fmt(n)} "
                        f"| {n - b:+.2f} |"
                    )
        lines.append("")
    if "timings" in results:
        lines += ["## Timings (wall clock, seconds)", "", "| step | seconds |", "|---|---|"]
        lines += [f"| {k} | {v:.0f} |" for k, v in results["timings"].items()]
        lines.append("")
    return "\n".join(lines)


def _save_curve(fig: plt.Figure, ax: plt.Axes, xlabel: str, title: str, path: Path) -> Path:
    """Label an mIoU-vs-traversals axis (integer ticks), save the figure, close it."""
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel(xlabel)
    ax.set_ylabel("mIoU (%)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_results(results: dict[str, Any], out: Path) -> list[Path]:
    """Per dataset: ``miou_vs_traversals``, ``miou_vs_prior_traversals`` (controlled, C2), ``per_class`` PNGs."""
    written = []
    for data, per_base in results["datasets"].items():
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        for k, (base, r) in enumerate(per_base.items()):
            color = f"C{k}"
            xs = sorted(int(t) for t in r["by_traversals"])
            for method, style in (("baseline", "--"), ("nmp", "-")):
                ys = [r["by_traversals"][str(x)][method]["miou"] for x in xs]
                ax.plot(xs, ys, style, marker="o", color=color, label=f"{base} {_LABEL[method]}")
        xlabel = "earlier traversals of the area (frames grouped by traversal index)"
        written.append(
            _save_curve(fig, ax, xlabel, f"mIoU vs earlier traversals ({data})", out / f"miou_vs_traversals_{data}.png")
        )

        controlled = {b: r["by_prior_traversals"] for b, r in per_base.items() if r.get("by_prior_traversals")}
        if controlled:
            fig, ax = plt.subplots(figsize=(6.4, 4.0))
            for k, (base, c) in enumerate(controlled.items()):
                xs = sorted(int(t) for t in c if t.isdigit())
                ax.plot(
                    xs, [c[str(x)]["nmp"]["miou"] for x in xs], "-", marker="o", color=f"C{k}", label=f"{base} +NMP"
                )
                if "baseline" in c:
                    ax.axhline(c["baseline"]["miou"], ls="--", color=f"C{k}", label=f"{base} baseline")
            xlabel = "traversals replayed into the prior before the scored one"
            path = out / f"miou_vs_prior_traversals_{data}.png"
            written.append(_save_curve(fig, ax, xlabel, f"Same frames, growing prior ({data})", path))

        fig, ax = plt.subplots(figsize=(7.0, 4.0))
        labels = [*CLASSES, "mIoU"]
        bars = [(base, m) for base, r in per_base.items() for m in r["methods"]]
        width = 0.8 / max(1, len(bars))
        for j, (base, method) in enumerate(bars):
            s = per_base[base]["methods"][method]
            vals = [s[f"iou_{c}"] for c in CLASSES] + [s["miou"]]
            ax.bar([i + j * width for i in range(len(labels))], vals, width, label=f"{base} {_LABEL[method]}")
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(labels))], labels)
        ax.set_ylabel("IoU (%)")
        ax.set_ylim(0, 100)  # room above the bars for the legend
        ax.set_title(f"IoU per class ({data})")
        ax.legend(fontsize=7, ncol=2, loc="upper left")
        fig.tight_layout()
        path = out / f"per_class_{data}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written


def write_results(results: dict[str, Any], out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(results, indent=1, allow_nan=True))
    (out / "results.md").write_text(markdown_table(results))
    return [out / "metrics.json", out / "results.md", *plot_results(results, out)]


def write_model_card(
    path: Path, *, config: Any, results: dict[str, Any], shipped: dict[str, str], command: str
) -> None:
    """``MODEL_CARD.md`` next to the shipped checkpoints: what they are, how made, how good, where not to trust."""
    gen = config.data.generate
    lines = [
        "# Model card: shipped NMP checkpoints",
        "",
        f"Made by `{command}` (experiment `{config.name}`, seed {config.seed}); every number below is from that run.",
        "For the shipped experiment that command is `make reproduce` (resumable; see docs/training.md).",
        "",
        "## Files",
        "",
        "| file | what | load with |",
        "|---|---|---|",
    ]
    for name, what in shipped.items():
        lines.append(f"| `{name}` | {what} | `model.load_checkpoint(path)` |")
    lines += [
        "",
        "`nmp.pt` is what `model.default_model()` and the client load by default.",
        "",
        "## Architecture",
        "",
        f"BEV {config.model.bev_x_range[1] - config.model.bev_x_range[0]:g} m × "
        f"{config.model.bev_y_range[1] - config.model.bev_y_range[0]:g} m at {config.model.resolution_m} m per cell "
        f"(the prior map's resolution), decoded {config.model.gt_scale}× finer; "
        f"C = {config.model.channels}; fusion preset `{config.model.nmp_preset}` (PE + C2P {config.model.c2p_dim}-d, "
        f"{config.model.c2p_heads} heads, {config.model.c2p_window}×{config.model.c2p_window} windows + ConvGRU).",
        "",
    ]
    for b in config.bases:
        lines.append(f"- `{b.name}`: encoder `{b.encoder}` {json.dumps(b.encoder_kwargs) if b.encoder_kwargs else ''}")
    lines += [
        "",
        "## Training data",
        "",
        f"Simulated (`nmp-sim dataset`): `{config.data.path}`"
        + (
            f", world `{gen.world}`, {gen.areas} areas × {gen.traversals} traversals "
            f"of {gen.scene_seconds:g} s at 2 Hz, "
            f"images {gen.height}×{gen.width}, mixed weather (clear/rain/night/night-rain), traffic."
            if gen
            else "."
        ),
        "Stage 1: single frames of the train areas. Stage 2: the encoder frozen; PE, C2P, ConvGRU and the "
        "decoder trained on each train area's traversals in time order, the prior detached and reset every epoch.",
        f"Stage 1: {config.stage1.epochs} epochs, batch {config.stage1.batch_size}, AdamW lr {config.stage1.lr}. "
        f"Stage 2: {config.stage2.epochs} epochs, {config.stage2.streams} areas side by side, lr {config.stage2.lr}.",
        "",
        "## Evaluation (chronological, prior starting empty)",
        "",
        f"`{config.data.name}`: the geography-disjoint test areas of the training city. "
        + "".join(f"`{h.name}`: a city no training data comes from, every area. " for h in config.eval.heldout),
        "",
    ]
    lines += markdown_table({"experiment": config.name, "datasets": results["datasets"]}).splitlines()[2:]
    lines += [
        "",
        "## Limitations",
        "",
        "- Trained and tested on simulated cameras only (procedural or SUMO road geometry, a ray-cast renderer). "
        "Real images look different; expect a large domain gap.",
        "- Small CPU-sized networks; absolute IoU is far below published nuScenes numbers and is not comparable.",
        "- The prior is only as good as the poses: the simulated poses are exact unless pose noise was configured.",
        "- Thresholded at 0.5; no calibration was done.",
        "",
    ]
    path.write_text("\n".join(lines))
