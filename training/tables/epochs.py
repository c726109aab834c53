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
            if res is None:
                continue
            scored = pipe.validation_step(base, seed)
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
            baseline = epochs_validation({"validation": r.get("validation_baseline")})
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
        fig, ax = plt.subplots(figsize=(4.8, 3.4))
        groups = sorted({budget(r)[0] for r in record["results"].values()})
        for stage1 in groups:  # one curve per stage-1 length, over stage 2's
            rows = sorted(
                (r for r in record["results"].values() if budget(r)[0] == stage1),
                key=lambda r: r["epochs"],
            )
            epochs = [r["epochs"] for r in rows]
            label = f", stage 1 {stage1}" if stage1 and len(groups) > 1 else ""
            if any(epochs_validation(r) is not None for r in rows):
                ax.plot(epochs, [epochs_validation(r) for r in rows], marker="o", label=f"+NMP, validation mean{label}")
            ax.plot(
                epochs,
                [r["exact"]["methods"]["nmp"]["miou"] for r in rows],
                marker="s",
                label=f"+NMP, test areas{label}",
            )
        ax.set_xlabel("stage-2 epochs")
        ax.set_ylabel("mIoU")
        ax.set_title("Table E: stage-1 and stage-2 epochs", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        return [save(fig, folder / "epochs.png")]
