"""Table E — how long the two stages train: +NMP after the main config's epochs and after its ``[[paper.variants]]``'
(their own stage 2, and their own stage 1 where its epochs differ; the ablation base, the first seed), chosen on the
real-road validation sets."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from nmp.training.report import fmt, header, plt, save, timings
from nmp.training.tables import Table, register_table

if TYPE_CHECKING:
    from nmp.training.pipeline import Pipeline


def epochs_validation(row: dict[str, Any]) -> float | None:
    """A row's +NMP mIoU on the validation sets, their mean (None: no validation result)."""
    sets = row.get("validation") or {}
    return sum(sets.values()) / len(sets) if sets else None


def epochs_validation_baseline(row: dict[str, Any]) -> float | None:
    """A row's matched-baseline mIoU on the validation sets, their mean (None: none recorded)."""
    return epochs_validation({"validation": row.get("validation_baseline")})


def budget(row: dict[str, Any]) -> tuple[int, int]:
    """``(stage-1 epochs, stage-2 epochs)`` of a row (stage 1 0: a record made before it was recorded)."""
    return row.get("stage1_epochs") or 0, row["epochs"]


def epochs_choice(record: dict[str, Any]) -> str | None:
    """The configuration with the best +NMP on the validation sets, never on the test areas (None: no validation)."""
    scores = {name: v for name, row in record["results"].items() if (v := epochs_validation(row)) is not None}
    return max(scores, key=scores.__getitem__, default=None)


@register_table
class Epochs(Table):
    name = "epochs"
    order = 6
    first_seed_only = True
    variants = "training length"

    def rows(self, pipeline: Pipeline) -> dict[str, Any]:
        """``{configuration: {"stage1_epochs", "epochs", "validation": {set: +NMP mIoU}, "validation_baseline":
        {set: matched baseline mIoU}, "exact"}}``, the main config and variants."""
        seed = pipeline.config.paper.seeds[0]
        out: dict[str, Any] = {}
        for name, pipe, base, res in pipeline.configurations(self.name):
            scored = pipe.validation_step(base, seed)  # before a missing row is skipped: status names these steps too
            if res is None:
                continue
            out[name] = {
                "stage1_epochs": pipe.config.stage1.epochs,
                "epochs": pipe.config.stage2.epochs,
                "validation": {v: r["exact"]["methods"]["nmp"]["miou"] for v, r in scored.items()},
                "validation_baseline": {v: r["exact"]["methods"]["baseline"]["miou"] for v, r in scored.items()},
                "exact": res["exact"],
            }
        return out

    def markdown(self, record: dict[str, Any]) -> tuple[str, list[str]]:
        lines = header(record, "Table E — stage-1 and stage-2 epochs")
        rows = sorted(record["results"].items(), key=lambda kv: budget(kv[1]))
        sets = sorted({s for _, r in rows for s in r.get("validation", {})})
        lines += [
            "Each row its own stage 2 of that many epochs, on its own stage 1 where the stage-1 epochs differ (the "
            f"ablation base, seed {record['seeds'][0]}, exact poses). The choice is made on the **validation** columns "
            "(the held-out areas of the real road networks trained on, and two real cities never trained on), never on "
            "the test areas of the last two.",
            "",
            "| configuration | stage-1 epochs | stage-2 epochs | "
            + "".join(f"validation {s}: +NMP | " for s in sets)
            + "validation mean | validation mean: matched baseline | test: matched baseline | test: +NMP |",
            "|---|---|---|" + "---|" * (len(sets) + 4),
        ]
        for name, r in rows:
            methods = r["exact"]["methods"]
            cells = [fmt(r.get("validation", {}).get(s)) for s in sets]
            baseline = epochs_validation_baseline(r)
            lines.append(
                f"| {name} | {r.get('stage1_epochs') or '–'} | {r['epochs']} | "
                + "".join(f"{c} | " for c in cells)
                + f"{fmt(epochs_validation(r))} | {fmt(baseline)} | {fmt(methods['baseline']['miou'])} | "
                f"{fmt(methods['nmp']['miou'])} |"
            )
        choice = epochs_choice(record)
        if choice is None:
            finding = "- no validation result (no `[[train_also]]` real road networks): this table makes no choice."
        else:
            chosen, main = record["results"][choice], record["results"].get("main")
            follows = (
                "follows it"
                if main is not None and budget(main) == budget(chosen)
                else "does **not** follow it yet"
                + (
                    f" (`[stage1] epochs = {main.get('stage1_epochs')}`, `[stage2] epochs = {main['epochs']}`)"
                    if main
                    else ""
                )
            )
            stage1 = f"stage 1 {chosen['stage1_epochs']}, " if chosen.get("stage1_epochs") is not None else ""
            finding = (
                f"- the choice, on the validation sets: {stage1}stage 2 {chosen['epochs']} epochs ({choice}, mean +NMP "
                f"{epochs_validation(chosen):.2f}); the paper config's training {follows}."
            )
        lines += ["", "## Findings", "", finding, "", timings(record)]
        return "\n".join(lines), [finding]

    def plots(self, record: dict[str, Any], folder: Path) -> list[Path]:
        # One panel per stage swept, the other stage held: the validation mean the choice is made on, +NMP and the
        # matched baseline, so a longer stage that lifts one and not the other shows.
        rows = [r for r in record["results"].values() if epochs_validation(r) is not None]
        fig, axes = plt.subplots(1, 2, figsize=(8.0, 3.4), sharey=True)
        for ax, swept in zip(axes, (1, 0)):  # budget() index: 1 stage 2, 0 stage 1
            held = 1 - swept
            for value in sorted({budget(r)[held] for r in rows}):
                line = sorted((r for r in rows if budget(r)[held] == value), key=lambda r: budget(r)[swept])
                if len({budget(r)[swept] for r in line}) < 2:
                    continue
                x = [budget(r)[swept] for r in line]
                tag = f"stage {held + 1} {value}"
                ax.plot(x, [epochs_validation(r) for r in line], marker="o", label=f"+NMP, {tag}")
                baseline = [epochs_validation_baseline(r) for r in line]
                ax.plot(x, baseline, marker="s", linestyle="--", label=f"matched baseline, {tag}")
            ax.set_xlabel(f"stage-{swept + 1} epochs")
            ax.grid(alpha=0.3)
            if ax.lines:
                ax.legend(fontsize=7)
        axes[0].set_ylabel("validation mean mIoU")
        fig.suptitle("Table E: stage-1 and stage-2 epochs (real-road validation sets)", fontsize=9)
        fig.tight_layout()
        return [save(fig, folder / "epochs.png")]
