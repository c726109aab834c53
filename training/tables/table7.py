"""Table 7 — prior resolution: mIoU, stored MB per km² of mapped road and uplink MB per km, the main config
against its ``[[paper.variants]]`` (its own runs each; training/evaluate_storage.py)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from nmp.contract.wire import UPLINK_BUDGET_MB_PER_KM
from nmp.training.evaluate_storage import measure_storage
from nmp.training.report import LABEL, NO_PRIOR_TARGET, fmt, header, mean_std, ms, no_prior_met, plt, save, timings
from nmp.training.tables import Table, register_table

if TYPE_CHECKING:
    from nmp.training.pipeline import Pipeline


def _table7_seeds(row: dict[str, Any], method: str) -> list[float]:
    """A row's mIoU of ``method`` per stage-2 seed; the first seed's only where ``by_seed`` lacks it (older
    records), none where the record has no such method at all."""
    by_seed = row.get("by_seed") or {"0": {m: v["miou"] for m, v in row["exact"]["methods"].items()}}
    if any(method not in v for v in by_seed.values()):
        first = row["exact"]["methods"].get(method)
        return [] if first is None else [first["miou"]]
    return [v[method] for v in by_seed.values()]


def _table7_no_prior(row: dict[str, Any]) -> list[float]:
    """+NMP without a prior minus the matched baseline, per seed: the no-prior control, at this resolution."""
    no_prior, baseline = _table7_seeds(row, "nmp_no_prior"), _table7_seeds(row, "baseline")
    return [n - b for n, b in zip(no_prior, baseline)]  # a record with the first seed's only: that seed's


def _fits_budget(row: dict[str, Any]) -> bool:
    return row["storage"]["uplink_mb_per_km"] <= UPLINK_BUDGET_MB_PER_KM


def validation_miou(row: dict[str, Any], method: str = "nmp") -> float | None:
    """A row's mean mIoU of ``method`` on the validation sets (real road networks' held-out areas), over the seeds
    made and then the sets; None where the row has no validation result."""
    sets = row.get("validation") or {}
    per_set = [mean_std([s[method] for s in seeds.values()])[0] for seeds in sets.values() if seeds]
    return sum(per_set) / len(per_set) if per_set else None


def table7_choice(record: dict[str, Any]) -> str | None:
    """The configuration Table 7 picks: the best +NMP on the validation sets within the uplink budget.

    The budget decides which resolutions a fleet can run at all; accuracy on the validation sets then picks among
    those — never the test areas' numbers (None: no row within the budget has a validation result).
    """
    fits = {n: v for n, r in record["results"].items() if _fits_budget(r) and (v := validation_miou(r)) is not None}
    return max(fits, key=fits.__getitem__, default=None)


@register_table
class Table7(Table):
    name = "table7"
    order = 4
    variants = "prior resolution"

    def evaluate(self, models, dataset, cache, refs, scored, *, threshold: float, progress: bool, desc: str) -> Any:
        return measure_storage(models, dataset, cache, refs, progress=progress, desc=desc)

    def rows(self, pipeline: Pipeline) -> dict[str, Any]:
        """``{configuration: {"resolution_m", "validation", "exact", "by_seed", "storage"}}``: the main resolution
        and its variants.

        ``validation`` is the mIoU of every seed on each validation set (``[[train_also]]``'s held-out areas of real
        road networks): the choice is made there.  ``exact`` and ``storage`` are the first seed's on the test areas;
        ``by_seed`` is the test areas' mIoU of every seed (matched baseline, +NMP, +NMP without a prior).
        """
        out: dict[str, Any] = {}
        cfg = pipeline.config
        # a variant may name fewer seeds (one over the uplink budget whatever it scores need not train three)
        variant_seeds = {cfg.variant(v).name: v.seeds for v in cfg.paper.variants if v.table == self.name}
        for name, pipe, base, res in pipeline.configurations(self.name):
            vc = pipe.config
            named = variant_seeds.get(vc.name)
            seeds = [s for s in cfg.paper.seeds if named is None or s in named]
            storage = pipe.evaluate_more(self.name, base, vc.model.nmp_preset, seeds[0], vc.data)
            validation: dict[str, dict[str, dict[str, float]]] = {}
            for seed in seeds:  # asked for before a missing row is skipped, so that status names these steps too
                for vname, v in pipe.validation_step(base, seed).items():
                    validation.setdefault(vname, {})[str(seed)] = {
                        m: v["exact"]["methods"][m]["miou"] for m in ("baseline", "nmp", "nmp_no_prior")
                    }
            if res is None or storage is None:
                continue
            by_seed = {str(seeds[0]): res}
            for seed in seeds[1:]:
                if (more := pipeline.configuration_step(pipe, base, seed)) is not None:
                    by_seed[str(seed)] = more
            out[name] = {
                "resolution_m": vc.model.resolution_m,
                "validation": validation,
                "exact": res["exact"],
                "by_seed": {
                    s: {m: r["exact"]["methods"][m]["miou"] for m in ("baseline", "nmp", "nmp_no_prior")}
                    for s, r in by_seed.items()
                },
                "storage": storage,
            }
        return out

    def markdown(self, record: dict[str, Any]) -> tuple[str, list[str]]:
        lines = header(record, "Table 7 — prior resolution: accuracy against storage and uplink")
        lines += [
            "Each row its own stage 1 and stage 2 on the same data (the main config's and its `[[paper.variants]]`), "
            "the ablation base, exact poses, Table 1's scored frames; mIoU over the stage-2 seeds made, "
            "the bytes of seed "
            f"{record['seeds'][0]}. Stored: every prior tile as the store keeps it "
            "(float16, zstd) over the mapped area; uplink: per traversal the changed cells of each tile as one 8-bit "
            "delta, zstd (the client's default), over the km driven (`training/evaluate_storage.py`).",
            "",
            "The choice is made on the **validation** columns: the held-out areas of the real road networks trained "
            "on (`[[train_also]]`), never on the test areas the other columns score.",
            "",
            "| configuration | prior cell (m) | seeds | validation: matched baseline | validation: +NMP "
            "| matched baseline | +NMP | gain | +NMP, no prior "
            "| no prior − baseline | stored MB / km² | uplink MB / km |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        rows = sorted(record["results"].items(), key=lambda kv: kv[1]["resolution_m"])
        nmp = {name: _table7_seeds(r, "nmp") for name, r in rows}
        baseline = {name: _table7_seeds(r, "baseline") for name, r in rows}
        gain = {name: [n - b for n, b in zip(nmp[name], baseline[name])] for name in nmp}
        no_prior = {name: _table7_seeds(r, "nmp_no_prior") for name, r in rows}
        no_prior_gap = {name: _table7_no_prior(r) for name, r in rows}
        for name, r in rows:
            st = r["storage"]
            lines += [
                f"| {name} | {r['resolution_m']:g} | {len(nmp[name])} | {fmt(validation_miou(r, 'baseline'))} | "
                f"{fmt(validation_miou(r))} | {ms(baseline[name])} | "
                f"{ms(nmp[name])} | {ms(gain[name])} | {ms(no_prior[name])} | "
                f"{ms(no_prior_gap[name])} | {fmt(st['stored_mb_per_km2'])} | {fmt(st['uplink_mb_per_km'])} |"
            ]
        findings = []
        if "main" in record["results"] and len(rows) > 1:
            main = record["results"]["main"]
            mean = {name: mean_std(v)[0] for name, v in nmp.items()}
            for name, r in rows:
                if name == "main":
                    continue
                d_nmp = mean[name] - mean["main"]
                d_gain = mean_std(gain[name])[0] - mean_std(gain["main"])[0]
                stored = r["storage"]["stored_mb_per_km2"] / main["storage"]["stored_mb_per_km2"]
                uplink = r["storage"]["uplink_mb_per_km"] / main["storage"]["uplink_mb_per_km"]
                findings.append(
                    f"- {name} ({r['resolution_m']:g} m) against the default ({main['resolution_m']:g} m): +NMP "
                    f"{d_nmp:+.2f} mIoU (gain {d_gain:+.2f}) for {stored:.2f}× the storage and "
                    f"{uplink:.2f}× the uplink."
                )
            fits = [(n, r) for n, r in rows if _fits_budget(r)]
            over = [f"{r['resolution_m']:g} m" for n, r in rows if not _fits_budget(r)]
            verdict = f"- within the uplink budget ({UPLINK_BUDGET_MB_PER_KM:g} MB/km): "
            verdict += ", ".join(f"{r['resolution_m']:g} m" for _, r in fits) or "none"
            verdict += f" (over it: {', '.join(over)})" if over else ""
            control = None
            if table7_choice(record) is None:
                verdict += "; no row has a validation result: Table 7 makes no choice (the test areas never pick)."
            if (name := table7_choice(record)) is not None:
                r = record["results"][name]
                seeds = f"{len(nmp[name])} seed" + ("s" if len(nmp[name]) > 1 else "")
                verdict += (
                    f"; of those the best +NMP on the validation sets is {r['resolution_m']:g} m "
                    f"({fmt(validation_miou(r))}; on the test areas {ms(nmp[name])}, {seeds})"
                )
                verdict += ", the default." if name == "main" else f", not the default ({ms(nmp['main'])})."
                if no_prior_gap[name]:  # the choice is on +NMP; the no-prior control is stated beside it, not folded in
                    gap = mean_std(no_prior_gap[name])[0]
                    met = "met" if no_prior_met(no_prior_gap[name]) else "**missed**"
                    others = ", ".join(
                        f"{o['resolution_m']:g} m {mean_std(no_prior[n])[0]:.2f}" for n, o in rows if n != name
                    )
                    control = (
                        f"- where there is no prior yet, {r['resolution_m']:g} m's +NMP is {gap:+.2f} mIoU against its "
                        f"own matched baseline (the no-prior control, {NO_PRIOR_TARGET}: {met}); "
                        "in absolute terms its "
                        f"+NMP without a prior is {mean_std(no_prior[name])[0]:.2f} ({others} at the others)."
                    )
            findings += [verdict, *([control] if control else [])]
        lines += ["", "## Findings", "", *(findings or ["- one configuration only: nothing to compare."]), ""]
        lines += [timings(record)]
        return "\n".join(lines), findings or ["one configuration only"]

    def plots(self, record: dict[str, Any], folder: Path) -> list[Path]:
        rows = sorted(record["results"].values(), key=lambda r: r["resolution_m"])
        res = [r["resolution_m"] for r in rows]
        fig, (a, b) = plt.subplots(1, 2, figsize=(8.0, 3.4))
        for method in ("baseline", "nmp"):
            m, sd = zip(*(mean_std(_table7_seeds(r, method)) for r in rows))
            a.errorbar(res, m, yerr=sd, marker="o", capsize=3, label=LABEL[method])
        a.set_xlabel("prior cell (m)")
        a.set_ylabel("mIoU")
        a.legend(fontsize=7)
        a.grid(alpha=0.3)
        b.plot(res, [r["storage"]["stored_mb_per_km2"] for r in rows], marker="o", label="stored MB / km²")
        b.plot(res, [r["storage"]["uplink_mb_per_km"] for r in rows], marker="s", label="uplink MB / km")
        b.axhline(UPLINK_BUDGET_MB_PER_KM, ls="--", lw=0.8, color="grey", label="uplink budget")
        b.set_xlabel("prior cell (m)")
        b.set_yscale("log")
        b.legend(fontsize=7)
        b.grid(alpha=0.3)
        fig.suptitle("Table 7: prior resolution", fontsize=10)
        fig.tight_layout()
        return [save(fig, folder / "table7.png")]
