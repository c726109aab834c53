"""Table 6 — the fusion ablation on one base, seed 0, the same budget each."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from nmp.contract.scene import CLASSES
from nmp.sim.localization import PoseError
from nmp.training.report import METRICS, PRESET_LABEL, first_of, fmt, header, plt, save
from nmp.training.tables import Table, register_table

if TYPE_CHECKING:
    from nmp.training.pipeline import Pipeline


def table6_validation(record: dict[str, Any]) -> dict[str, float]:
    """Each preset's +NMP mIoU on the validation sets, their mean (presets without a validation result left out)."""
    out: dict[str, float] = {}
    for per_preset in record["results"].values():
        for preset, r in per_preset.items():
            if (sets := r.get("validation")) and preset not in out:
                out[preset] = sum(sets.values()) / len(sets)
    return out


def table6_choice(record: dict[str, Any]) -> str | None:
    """The fusion Table 6 picks: the best +NMP on the validation sets, never on the test sets (None: no validation)."""
    scores = table6_validation(record)
    return max(scores, key=scores.__getitem__, default=None)


@register_table
class Table6(Table):
    name = "table6"
    order = 5
    first_seed_only = True

    def rows(self, pipeline: Pipeline) -> dict[str, Any]:
        """``{test set: {preset: exact-pose results + "validation"}}``; ``validation``: the preset's +NMP mIoU on each
        validation set (real road networks' held-out areas), where the choice of the fusion is made."""
        cfg = pipeline.config
        base = cfg.base(cfg.paper.ablation_base)
        seed = cfg.paper.seeds[0]
        out: dict[str, Any] = {}
        for preset in cfg.paper.ablation_presets:
            validation = {}
            for data in pipeline.validation:
                if (res := pipeline.evaluate(base, preset, seed, data, [PoseError()], False)) is not None:
                    validation[data.name] = res["exact"]["methods"]["nmp"]["miou"]
            for data in pipeline.datasets:
                if preset == cfg.model.nmp_preset:  # Table 1's own step (one file per base, preset, seed, data)
                    res = pipeline.evaluate(base, preset, seed, data, pipeline.levels, pipeline.controlled(data, seed))
                else:
                    res = pipeline.evaluate(base, preset, seed, data, [PoseError()], False)
                if res is not None:
                    out.setdefault(data.name, {})[preset] = {**res["exact"], "validation": validation}
        return out

    def markdown(self, record: dict[str, Any]) -> tuple[str, list[str]]:
        lines = header(record, "Table 6 — fusion ablation")
        lines += [
            "Every row: stage 2 with the same epochs, data and dropout on the same frozen encoder; exact poses.",
            "",
        ]
        targets = []
        for data, per_preset in record["results"].items():
            lines += [f"## {data}", "", "| fusion | " + " | ".join(CLASSES) + " | mIoU | gain |"]
            lines.append("|---|" + "---|" * (len(CLASSES) + 2))
            first = first_of(per_preset)["methods"]
            lines.append("| matched baseline | " + " | ".join(fmt(first["baseline"][m]) for m in METRICS) + " | – |")
            for preset, r in per_preset.items():
                cells = [fmt(r["methods"]["nmp"][m]) for m in METRICS]
                lines.append(
                    f"| {PRESET_LABEL.get(preset, preset)} | " + " | ".join(cells) + f" | {r['gain']['miou']:+.2f} |"
                )
            best = max(per_preset, key=lambda p: per_preset[p]["methods"]["nmp"]["miou"])
            targets.append(
                f"- {data}: best fusion {PRESET_LABEL.get(best, best)} "
                f"({per_preset[best]['methods']['nmp']['miou']:.2f}); "
                + (
                    "the full model is best."
                    if best == "nmp"
                    else "**the full model is not the best** (see docs/training.md)."
                )
            )
            lines.append("")
        choice = table6_choice(record)
        targets.append(
            f"- the choice, on the validation sets: {PRESET_LABEL.get(choice, choice)} "
            f"(mean +NMP mIoU {table6_validation(record)[choice]:.2f}); the paper config's default follows it."
            if choice is not None
            else "- no validation result (no `[[train_also]]` real road networks): this table makes no choice."
        )
        lines += ["## Findings", "", *targets, ""]
        return "\n".join(lines), targets

    def plots(self, record: dict[str, Any], folder: Path) -> list[Path]:
        datasets = list(record["results"])
        presets = list(record["results"][datasets[0]])
        fig, ax = plt.subplots(figsize=(7.5, 4.0))
        width = 0.8 / len(datasets)
        for j, data in enumerate(datasets):
            vals = [record["results"][data][p]["gain"]["miou"] for p in presets]
            ax.bar([i + j * width for i in range(len(presets))], vals, width, label=data)
        ax.set_xticks(
            [i + 0.4 - width / 2 for i in range(len(presets))], [PRESET_LABEL.get(p, p) for p in presets], fontsize=7
        )
        ax.set_ylabel("mIoU gain over matched baseline")
        ax.set_title("Table 6: fusion ablation")
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        return [save(fig, folder / "table6.png")]
