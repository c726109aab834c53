"""Table 2 — vector output: Chamfer-distance AP at 0.5 / 1.0 / 1.5 m per class, matched baseline and
+NMP, the first seed (training/evaluate_vectors.py)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nmp.training.evaluate_vectors import evaluate_vectors
from nmp.training.report import LABEL, fmt, header, plt, save, timings
from nmp.training.tables import Table, register_table

if TYPE_CHECKING:
    from nmp.training.pipeline import Pipeline


_AP_CLASSES = ("divider", "crossing", "boundary", "mAP")


@register_table
class Table2(Table):
    name = "table2"
    order = 40
    first_seed_only = True

    def evaluate(self, models, dataset, cache, refs, scored, *, threshold: float, progress: bool, desc: str) -> Any:
        return evaluate_vectors(models, dataset, cache, refs, scored, threshold=threshold, progress=progress, desc=desc)

    def rows(self, pipeline: Pipeline) -> dict[str, Any]:
        """``{dataset: {base: results}}``: Chamfer-distance AP of the matched baseline and +NMP, first seed."""
        cfg = pipeline.config
        seed = cfg.paper.seeds[0]
        out: dict[str, Any] = {}
        for data in pipeline.datasets:
            for base in cfg.bases:
                res = pipeline.evaluate_more(self.name, base, cfg.model.nmp_preset, seed, data)
                if res is not None:
                    out.setdefault(data.name, {})[base.name] = res
        return out

    def markdown(self, record: dict[str, Any]) -> tuple[str, list[str]]:
        lines = header(record, "Table 2 — vector output: Chamfer-distance AP")
        lines += [
            "The thresholded local map vectorised (`evaluation/vectors.py`: skeletons → polylines for dividers and "
            "boundaries, polygons for crossings) and matched to the world's own vectors by Chamfer distance, "
            f"AP at 0.5 / 1.0 / 1.5 m (HDMapNet / VectorMapNet protocol, `evaluation/vector_ap.py`); seed "
            f"{record['seeds'][0]}, exact poses, the scored frames of Table 1. AP in %.",
            "",
        ]
        findings: list[str] = []
        for data, per_base in record["results"].items():
            for base, res in per_base.items():
                lines += [f"## {data}, {base} ({res['frames']} frames)", ""]
                lines += ["| method | " + " | ".join(f"{c} @0.5 / 1.0 / 1.5" for c in _AP_CLASSES) + " |"]
                lines += ["|---" * (1 + len(_AP_CLASSES)) + "|"]
                for method, ap in res["ap"].items():
                    cells = [" / ".join(fmt(ap[c][t]) for t in ("0.5", "1.0", "1.5")) for c in _AP_CLASSES]
                    lines += [f"| {LABEL.get(method, method)} | " + " | ".join(cells) + " |"]
                lines += [""]
                gain = (res.get("gain") or {}).get("map")
                findings.append(f"- {data}, {base}: +NMP over the matched baseline {fmt(gain)} mAP (no target set).")
        lines += ["## Findings", "", *findings, "", timings(record)]
        return "\n".join(lines), findings

    def plots(self, record: dict[str, Any], folder: Path) -> list[Path]:
        labels, base_map, nmp_map = [], [], []
        for data, per_base in record["results"].items():
            for base, res in per_base.items():
                labels.append(f"{data}\n{base}")
                base_map.append(res["ap"].get("baseline", {}).get("mAP", {}).get("mean", float("nan")))
                nmp_map.append(res["ap"].get("nmp", {}).get("mAP", {}).get("mean", float("nan")))
        fig, ax = plt.subplots(figsize=(max(4.0, 1.6 * len(labels)), 3.6))
        x = np.arange(len(labels))
        ax.bar(x - 0.2, base_map, 0.4, label=LABEL["baseline"])
        ax.bar(x + 0.2, nmp_map, 0.4, label=LABEL["nmp"])
        ax.set_xticks(x, labels, fontsize=7)
        ax.set_ylabel("mAP (%), mean of 0.5 / 1.0 / 1.5 m")
        ax.set_title("Table 2: vector output")
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        return [save(fig, folder / "table2.png")]
