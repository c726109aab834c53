"""Table 1 — does the prior help? The stage-1 base, the matched baseline and +NMP (and +NMP without a
prior as its own row) per base model, dataset and localisation error level; mean ± std over the stage-2 seeds."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from matplotlib.ticker import MaxNLocator

from nmp.contract.scene import CLASSES
from nmp.sim.localization import PoseError
from nmp.training.report import (
    LABEL,
    METRICS,
    NO_PRIOR_TARGET,
    bar_chart,
    first_of,
    fmt,
    header,
    mean_std,
    ms,
    no_prior_gap,
    no_prior_gaps,
    no_prior_met,
    plt,
    save,
    seed_values,
    timings,
)
from nmp.training.tables import Table, register_table

if TYPE_CHECKING:
    from nmp.training.pipeline import Pipeline


NOISE_TARGET = 4.0  # the gain under localisation error: at 0.5 m / 0.5°, +NMP ≥ matched baseline + 4 mIoU
CONTROL_TARGET = 4.0  # the prior's value: +NMP ≥ the capacity-matched control + 4 mIoU on every test set


@register_table
class Table1(Table):
    name = "table1"
    order = 10

    def rows(self, pipeline: Pipeline) -> dict[str, Any]:
        """``{dataset: {base: {level: {seed: results}}}}`` for the config's NMP preset.

        At exact poses each seed's results also hold the capacity-matched control (``methods["capacity_control"]``:
        the same architecture trained and scored with the prior always empty) and +NMP's gain over it.
        """
        cfg = pipeline.config
        control = pipeline.capacity_control()
        out: dict[str, Any] = {}
        for seed in cfg.paper.seeds:
            for base in cfg.bases:
                for data in pipeline.datasets:
                    res = pipeline.evaluate(
                        base, cfg.model.nmp_preset, seed, data, pipeline.levels, pipeline.controlled(data, seed)
                    )
                    if control is not None:  # made (or named missing) whether or not +NMP's step is there yet
                        ctrl = control.evaluate(base, cfg.model.nmp_preset, seed, data, [PoseError()], False)
                        if res is not None and ctrl is not None:
                            exact = res["exact"]
                            exact["methods"]["capacity_control"] = ctrl["exact"]["methods"]["nmp_no_prior"]
                            exact["gain_over_control"] = {
                                m: exact["methods"]["nmp"][m] - exact["methods"]["capacity_control"][m] for m in METRICS
                            }
                    for label, r in (res or {}).items():
                        out.setdefault(data.name, {}).setdefault(base.name, {}).setdefault(label, {})[str(seed)] = r
        if control is not None:
            pipeline.absorb(control)
        return out

    def markdown(self, record: dict[str, Any]) -> tuple[str, list[str]]:
        lines = header(record, "Table 1 — does the prior help? (fair: against a matched baseline)")
        targets: list[str] = []
        for data, per_base in record["results"].items():
            exact = {b: levels["exact"] for b, levels in per_base.items()}
            any_r = first_of(first_of(exact))
            lines += [
                f"## {data} ({any_r['areas']} areas of `{any_r['map_id']}`, {any_r['scored_frames']} scored frames of "
                f"{any_r['replayed_frames']} replayed)",
                "",
                "Exact poses:",
                "",
                "| base model | method | " + " | ".join(CLASSES) + " | mIoU |",
                "|---|---|" + "---|" * (len(CLASSES) + 1),
            ]
            for base, per_seed in exact.items():
                for method in ("base", "baseline", "capacity_control", "nmp", "nmp_no_prior"):
                    if method == "capacity_control" and not any("gain_over_control" in r for r in per_seed.values()):
                        continue
                    cells = [ms(seed_values(per_seed, method, m)) for m in METRICS]
                    lines.append(f"| {base} | {LABEL[method]} | " + " | ".join(cells) + " |")
                gains = [ms([r["gain"][m] for r in per_seed.values()]) for m in METRICS]
                lines.append(f"| {base} | **gain over matched baseline** | " + " | ".join(gains) + " |")
                over = [r["gain_over_control"] for r in per_seed.values() if "gain_over_control" in r]
                if over:
                    cells = [ms([g[m] for g in over]) for m in METRICS]
                    lines.append(
                        f"| {base} | **gain over capacity control** (the prior's value) | " + " | ".join(cells) + " |"
                    )
                    g, _ = mean_std([o["miou"] for o in over])
                    targets.append(
                        f"- {data}, {base}: +NMP over the capacity-matched control {g:+.2f} mIoU "
                        f"(target ≥ +{CONTROL_TARGET:g}): **{'met' if g >= CONTROL_TARGET else 'missed'}**."
                    )
                no_prior = no_prior_gap(per_seed)
                first, _ = mean_std([(r["first_drive_vs_baseline"] or {}).get("miou") for r in per_seed.values()])
                ok = no_prior_met(no_prior_gaps(per_seed))
                targets.append(
                    f"- {data}, {base}: +NMP without a prior vs matched baseline {no_prior:+.2f} mIoU "
                    f"({NO_PRIOR_TARGET}): **{'met' if ok else 'missed'}**; first drive (traversal 0, "
                    f"intra-trip prior only) {first:+.2f}."
                )
            levels = list(first_of(per_base))
            lines += [
                "",
                "mIoU by localisation error (per-traversal offset σ, plus drift and jitter; sim/localization.py):",
                "",
                "| base model | method | " + " | ".join(levels) + " |",
                "|---|---|" + "---|" * len(levels),
            ]
            for base, by_level in per_base.items():
                for method in ("baseline", "nmp"):
                    row = [ms(seed_values(by_level[lv], method)) for lv in levels]
                    lines.append(f"| {base} | {LABEL[method]} | " + " | ".join(row) + " |")
                row = [ms([r["gain"]["miou"] for r in by_level[lv].values()]) for lv in levels]
                lines.append(f"| {base} | gain | " + " | ".join(row) + " |")
                noisy = next((lv for lv in levels if lv.startswith("0.5 m")), None)
                if noisy:
                    g, _ = mean_std([r["gain"]["miou"] for r in by_level[noisy].values()])
                    targets.append(
                        f"- {data}, {base}: gain at {noisy} {g:+.2f} mIoU (target ≥ +{NOISE_TARGET:g}): "
                        f"**{'met' if g >= NOISE_TARGET else 'missed'}**."
                    )
            lines += ["", "First drive of each area (traversal 0: the prior holds only what this drive wrote):", ""]
            lines += ["| base model | matched baseline | +NMP | +NMP, no prior |", "|---|---|---|---|"]
            for base, per_seed in exact.items():
                cells = [ms(seed_values(per_seed, m, group="first_drive")) for m in ("baseline", "nmp", "nmp_no_prior")]
                lines.append(f"| {base} | " + " | ".join(cells) + " |")
            curve = {
                b: first_of(p)["by_prior_traversals"]
                for b, p in exact.items()
                if first_of(p).get("by_prior_traversals")
            }
            if curve:
                ks = sorted({int(k) for c in curve.values() for k in c if k.isdigit()})
                lines += [
                    "",
                    "Controlled curve (first seed): each area's last traversal after replaying its first k into an "
                    "empty prior (the same frames for every k):",
                    "",
                    "| base model | " + " | ".join(f"k={k}" for k in ks) + " | matched baseline |",
                    "|---|" + "---|" * (len(ks) + 1),
                ]
                for base, c in curve.items():
                    cells = [fmt(c[str(k)]["nmp"]["miou"]) for k in ks] + [fmt(c.get("baseline", {}).get("miou"))]
                    lines.append(f"| {base} | " + " | ".join(cells) + " |")
            lines.append("")
        lines += ["## Targets", "", *targets, "", timings(record)]
        return "\n".join(lines), targets

    def plots(self, record: dict[str, Any], folder: Path) -> list[Path]:
        methods = {m: LABEL[m] for m in ("base", "baseline", "nmp", "nmp_no_prior")}
        written = [
            bar_chart(record, methods, "Table 1: exact poses (error bars: std over seeds)", folder / "table1.png")
        ]
        datasets = list(record["results"])
        bases = list(dict.fromkeys(b for d in datasets for b in record["results"][d]))

        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        for k, base in enumerate(bases):
            for data, style in zip(datasets, ("-", "--", ":")):
                levels = record["results"][data].get(base)
                if not levels:
                    continue
                xs = [r["pose_error"]["offset_m"] for r in (first_of(v) for v in levels.values())]
                ys = [mean_std([r["gain"]["miou"] for r in v.values()])[0] for v in levels.values()]
                ax.plot(xs, ys, style, marker="o", color=f"C{k}", label=f"{base}, {data}")
        ax.axhline(NOISE_TARGET, color="grey", lw=0.8, ls="-.", label=f"target at 0.5 m (+{NOISE_TARGET:g})")
        ax.set_xlabel("localisation error: per-traversal offset σ (m, and degrees)")
        ax.set_ylabel("+NMP − matched baseline (mIoU)")
        ax.set_title("Gain under localisation error")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        written.append(save(fig, folder / "table1_pose_error.png"))

        main = datasets[0]
        curves = {
            b: first_of(r["exact"]).get("by_prior_traversals") for b in bases if (r := record["results"][main].get(b))
        }
        if any(curves.values()):
            fig, ax = plt.subplots(figsize=(6.4, 4.0))
            for k, (base, c) in enumerate(curves.items()):
                if not c:
                    continue
                xs = sorted(int(t) for t in c if t.isdigit())
                ax.plot(
                    xs, [c[str(x)]["nmp"]["miou"] for x in xs], "-", marker="o", color=f"C{k}", label=f"{base} +NMP"
                )
                ax.axhline(c["baseline"]["miou"], ls="--", color=f"C{k}", label=f"{base} matched baseline")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_xlabel("earlier traversals replayed into the prior")
            ax.set_ylabel("mIoU (%)")
            ax.set_title(f"Same frames, growing prior ({main})")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
            fig.tight_layout()
            written.append(save(fig, folder / f"miou_vs_prior_traversals_{main}.png"))
        return written
