"""Table 4 — intra-trip (prior reset every traversal) against inter-trip (accumulated), on Table 1's runs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from nmp.contract.scene import CLASSES
from nmp.training.report import LABEL, METRICS, bar_chart, first_of, header, mean_std, ms, seed_values
from nmp.training.tables import register_table
from nmp.training.tables.table1 import Table1

# What earlier drives must add: inter-trip ≥ intra-trip + 3 mIoU on real road networks, + 4 on the
# procedural cities, whose drives the model was trained on the like of.
INTER_TARGET_REAL, INTER_TARGET_PROCEDURAL = 3.0, 4.0


def inter_target(map_id: str) -> float:
    """The inter-over-intra target of a test set, from its world's map id (``sim.procedural`` names its ``city-*``)."""
    return INTER_TARGET_PROCEDURAL if map_id.startswith("city-") else INTER_TARGET_REAL


@register_table
class Table4(Table1):
    """Table 1's rows (its evaluations score intra-trip at exact poses beside inter-trip), told another way."""

    name = "table4"
    order = 20

    def markdown(self, record: dict[str, Any]) -> tuple[str, list[str]]:
        lines = header(record, "Table 4 — intra-trip vs inter-trip prior")
        lines += [
            "Intra-trip: the prior is reset at the start of every traversal (only the drive's own earlier frames). "
            "Inter-trip: the prior accumulated over every earlier traversal of the area. Exact poses.",
            "",
        ]
        targets = []
        for data, per_base in record["results"].items():
            lines += [f"## {data}", "", "| base model | method | " + " | ".join(CLASSES) + " | mIoU |"]
            lines.append("|---|---|" + "---|" * (len(CLASSES) + 1))
            for base, levels in per_base.items():
                per_seed = levels["exact"]
                for method in ("baseline", "nmp_intra", "nmp"):
                    label = "+NMP inter-trip" if method == "nmp" else LABEL[method]
                    lines.append(
                        f"| {base} | {label} | "
                        + " | ".join(ms(seed_values(per_seed, method, m)) for m in METRICS)
                        + " |"
                    )
                d, _ = mean_std([r["gain_inter_over_intra"]["miou"] for r in per_seed.values()])
                intra, _ = mean_std(
                    [r["methods"]["nmp_intra"]["miou"] - r["methods"]["baseline"]["miou"] for r in per_seed.values()]
                )
                lines.append(f"| {base} | inter − intra | | | | **{d:+.2f}** |")
                target = inter_target(first_of(per_seed)["map_id"])
                targets.append(
                    f"- {data}, {base}: intra-trip over matched baseline {intra:+.2f}; "
                    f"inter-trip over intra-trip {d:+.2f} "
                    f"mIoU (target ≥ +{target:g}): **{'met' if d >= target else 'missed'}**."
                )
            lines.append("")
        lines += ["## Targets", "", *targets, ""]
        return "\n".join(lines), targets

    def plots(self, record: dict[str, Any], folder: Path) -> list[Path]:
        methods = {"baseline": LABEL["baseline"], "nmp_intra": LABEL["nmp_intra"], "nmp": "+NMP inter-trip"}
        return [bar_chart(record, methods, "Table 4: intra- vs inter-trip", folder / "table4.png")]
