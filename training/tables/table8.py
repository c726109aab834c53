"""Table 8 — the split: the ablation base trained on the geography split (Table 1's runs) and on a naive
one whose train and test traversals share roads, scored on the same frames."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from nmp.sim.localization import PoseError
from nmp.training.report import LABEL, fmt, header, plt, save, timings
from nmp.training.tables import Table, register_table

if TYPE_CHECKING:
    from nmp.training.pipeline import Pipeline


@register_table
class Table8(Table):
    name = "table8"
    order = 60
    first_seed_only = True
    variants = "split"

    def rows(self, pipeline: Pipeline) -> dict[str, Any]:
        """``{data: {"geography"|"naive": exact-pose results}}``: models trained on each split, on the same frames.

        The frames are the naive split's test scenes (the test areas' even traversals), which both can score:
        the geography-trained runs are Table 1's; the naive-trained ones the ``table8`` variant's own.
        """
        cfg = pipeline.config
        seed = cfg.paper.seeds[0]
        out: dict[str, Any] = {}
        for pipe in pipeline.variant_pipelines(self.name):
            vc = pipe.config
            base = vc.base(cfg.paper.ablation_base)
            geo = pipeline.evaluate(base, cfg.model.nmp_preset, seed, vc.data, [PoseError()], False)
            naive = pipe.evaluate(base, vc.model.nmp_preset, seed, vc.data, [PoseError()], False)
            pipeline.absorb(pipe)
            if geo is not None and naive is not None:
                out[vc.data.name] = {"geography": geo["exact"], "naive": naive["exact"]}
        return out

    def markdown(self, record: dict[str, Any]) -> tuple[str, list[str]]:
        lines = header(record, "Table 8 — the split: geography-disjoint against naive")
        lines += [
            "The ablation base trained twice: on the geography split (train and test areas on either side of a line; "
            "Table 1's runs) and on a naive split of the same scenes whose training also drives the test areas' odd "
            "traversals (train and test share roads, as nuScenes' original split). Both scored on the same frames: the "
            f"test areas' even traversals; seed {record['seeds'][0]}, exact poses.",
            "",
            "| data | trained on | matched baseline | +NMP | gain |",
            "|---|---|---|---|---|",
        ]
        findings = []
        for data, per_split in record["results"].items():
            for split in ("geography", "naive"):
                m = per_split[split]["methods"]
                gain = (per_split[split].get("gain") or {}).get("miou")
                lines += [
                    f"| {data} | {split} | {fmt(m['baseline']['miou'])} | {fmt(m['nmp']['miou'])} | {fmt(gain)} |"
                ]
            geo, naive = per_split["geography"]["methods"], per_split["naive"]["methods"]
            findings.append(
                f"- {data}: training on the test roads changes the matched baseline by "
                f"{naive['baseline']['miou'] - geo['baseline']['miou']:+.2f} and +NMP by "
                f"{naive['nmp']['miou'] - geo['nmp']['miou']:+.2f} mIoU (one seed each): "
                "what a split that shares roads "
                "would add to every number of the other tables."
            )
        lines += ["", "## Findings", "", *(findings or ["- no table8 variant in the config."]), "", timings(record)]
        return "\n".join(lines), findings or ["no table8 variant"]

    def plots(self, record: dict[str, Any], folder: Path) -> list[Path]:
        fig, ax = plt.subplots(figsize=(5.0, 3.4))
        labels, x = [], 0
        for data, per_split in record["results"].items():
            for split in ("geography", "naive"):
                m = per_split[split]["methods"]
                ax.bar(x - 0.2, m["baseline"]["miou"], 0.4, color="C0", label=LABEL["baseline"] if x == 0 else None)
                ax.bar(x + 0.2, m["nmp"]["miou"], 0.4, color="C1", label=LABEL["nmp"] if x == 0 else None)
                labels.append(f"{data}\n{split}")
                x += 1
        ax.set_xticks(range(len(labels)), labels, fontsize=7)
        ax.set_ylabel("mIoU, same frames")
        ax.set_title("Table 8: the split")
        ax.grid(axis="y", alpha=0.3)
        ax.set_ylim(0, 100)  # room for the legend above the bars
        ax.legend(fontsize=7, loc="upper center", ncols=2)
        fig.tight_layout()
        return [save(fig, folder / "table8.png")]
