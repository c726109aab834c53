"""Table E — how long stage 2 trains: +NMP after the main config's epochs and after its ``[[paper.variants]]``'
(the same stage 1, their own stage 2, the ablation base, the first seed), chosen on the real-road validation sets."""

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


def epochs_choice(record: dict[str, Any]) -> str | None:
    """The configuration with the best +NMP on the validation sets, never on the test areas (None: no validation)."""
    scores = {name: v for name, row in record["results"].items() if (v := epochs_validation(row)) is not None}
    return max(scores, key=scores.__getitem__, default=None)


@register_table
class Epochs(Table):
    name = "epochs"
    order = 6
    first_seed_only = True
    variants = "stage-2 epochs"

    def rows(self, pipeline: Pipeline) -> dict[str, Any]:
        """``{configuration: {"epochs", "validation": {set: +NMP mIoU}, "exact"}}``, the main config and variants."""
        seed = pipeline.config.paper.seeds[0]
        out: dict[str, Any] = {}
        for name, pipe, base, res in pipeline.configurations(self.name):
            if res is None:
                continue
            validation = {v: r["exact"]["methods"]["nmp"]["miou"] for v, r in pipe.validation_step(base, seed).items()}
            out[name] = {"epochs": pipe.config.stage2.epochs, "validation": validation, "exact": res["exact"]}
        return out

    def markdown(self, record: dict[str, Any]) -> tuple[str, list[str]]:
        lines = header(record, "Table E — stage-2 epochs")
        rows = sorted(record["results"].items(), key=lambda kv: kv[1]["epochs"])
        sets = sorted({s for _, r in rows for s in r.get("validation", {})})
        lines += [
            "Each row the same stage 1 and its own stage 2 of that many epochs (the ablation base, seed "
            f"{record['seeds'][0]}, exact poses). The choice is made on the **validation** columns (the held-out areas "
            "of the real road networks trained on), never on the test areas of the last two.",
            "",
            "| configuration | stage-2 epochs | "
            + "".join(f"validation {s}: +NMP | " for s in sets)
            + "validation mean | test: matched baseline | test: +NMP |",
            "|---|---|" + "---|" * (len(sets) + 3),
        ]
        for name, r in rows:
            methods = r["exact"]["methods"]
            cells = [fmt(r.get("validation", {}).get(s)) for s in sets]
            lines.append(
                f"| {name} | {r['epochs']} | "
                + "".join(f"{c} | " for c in cells)
                + f"{fmt(epochs_validation(r))} | {fmt(methods['baseline']['miou'])} | {fmt(methods['nmp']['miou'])} |"
            )
        choice = epochs_choice(record)
        if choice is None:
            finding = "- no validation result (no `[[train_also]]` real road networks): this table makes no choice."
        else:
            chosen, main = record["results"][choice], record["results"].get("main")
            follows = (
                "follows it"
                if main is not None and main["epochs"] == chosen["epochs"]
                else "does **not** follow it yet" + (f" (`[stage2] epochs = {main['epochs']}`)" if main else "")
            )
            finding = (
                f"- the choice, on the validation sets: {chosen['epochs']} epochs ({choice}, mean +NMP "
                f"{epochs_validation(chosen):.2f}); the paper config's stage 2 {follows}."
            )
        lines += ["", "## Findings", "", finding, "", timings(record)]
        return "\n".join(lines), [finding]

    def plots(self, record: dict[str, Any], folder: Path) -> list[Path]:
        rows = sorted(record["results"].values(), key=lambda r: r["epochs"])
        fig, ax = plt.subplots(figsize=(4.8, 3.4))
        epochs = [r["epochs"] for r in rows]
        if any(epochs_validation(r) is not None for r in rows):
            ax.plot(epochs, [epochs_validation(r) for r in rows], marker="o", label="+NMP, validation mean")
        ax.plot(epochs, [r["exact"]["methods"]["nmp"]["miou"] for r in rows], marker="s", label="+NMP, test areas")
        ax.set_xlabel("stage-2 epochs")
        ax.set_ylabel("mIoU")
        ax.set_title("Table E: stage-2 epochs", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        return [save(fig, folder / "epochs.png")]
