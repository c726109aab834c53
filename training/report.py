"""The tables as files: ``results.json`` (with commit and digests), ``results.md``, PNG plots; the model card.

Every number printed here is read from the record that :mod:`training.pipeline` measured; the
targets of issue 8 are checked against it and stated as met or missed with the numbers.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from nmp.contract.scene import CLASSES  # noqa: E402
from nmp.contract.wire import UPLINK_BUDGET_MB_PER_KM  # noqa: E402

__all__ = [
    "LABEL",
    "evaluation_markdown",
    "mean_std",
    "paper_summary",
    "splice_summary",
    "table7_choice",
    "write_model_card",
    "write_table",
]

LABEL = {
    "base": "base (stage 1)",
    "baseline": "matched baseline",
    "nmp": "+NMP",
    "nmp_intra": "+NMP intra-trip",
    "nmp_no_prior": "+NMP, no prior",
}
METRICS = [*(f"iou_{c}" for c in CLASSES), "miou"]
NO_PRIOR_MARGIN = 0.5  # issue 8: +NMP without a prior ≥ matched baseline − 0.5 mIoU
NOISE_TARGET = 4.0  # issue 8: at 0.5 m / 0.5°, +NMP ≥ matched baseline + 4 mIoU
INTER_TARGET = 3.0  # issue 8: inter-trip ≥ intra-trip + 3 mIoU


def mean_std(values: list[float | None]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for one value; NaN for none)."""
    arr = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=np.float64)
    if arr.size == 0:
        return float("nan"), float("nan")
    return float(arr.mean()), float(arr.std(ddof=1)) if arr.size > 1 else 0.0


def _fmt(v: float | None) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"


def _ms(values: list[float | None]) -> str:
    m, s = mean_std(values)
    if math.isnan(m):
        return "–"
    return f"{m:.2f}" if len(values) == 1 else f"{m:.2f} ± {s:.2f}"


def _seeds(per_seed: dict[str, Any], method: str, metric: str = "miou", group: str = "methods") -> list:
    return [r[group].get(method, {}).get(metric) for r in per_seed.values()]


def _no_prior_gap(per_seed: dict[str, Any]) -> float:
    """Issue 8's control: +NMP without a prior minus the matched baseline (mIoU), mean over the seeds."""
    return mean_std([r["no_prior_vs_baseline"]["miou"] for r in per_seed.values()])[0]


def _header(record: dict[str, Any], title: str) -> list[str]:
    lines = [
        f"# {title}",
        "",
        f"Made by `{record['command']}` at commit `{record['commit']}` (config `{record['config']}` digest "
        f"`{record['config_digest']}`, code digest `{record['code_digest']}`, table digest `{record['digest']}`), "
        f"{record['threads']} threads, {record['seconds'] / 60:.1f} min. Stage-2 seeds: {record['seeds']} "
        "(mean ± sample std where there are several). IoU in %, 0.15 m raster, summed over the scored frames; "
        "prior starting empty, frames replayed in time order.",
        "",
    ]
    if not record.get("complete", True):
        missing = ", ".join(f"`{m}`" for m in record["missing_steps"])
        lines += [
            f"> **Partial table** (`--partial`): made from the evaluation steps there were; still to run: {missing}. "
            "Means and deviations below are over the seeds present.",
            "",
        ]
    return lines


def _first(results: dict[str, Any]) -> dict[str, Any]:
    return next(iter(results.values()))


# ---- Table 1 ---------------------------------------------------------------------------------------------


def _table1(record: dict[str, Any]) -> tuple[str, list[str]]:
    lines = _header(record, "Table 1 — does the prior help? (fair: against a matched baseline)")
    targets: list[str] = []
    for data, per_base in record["results"].items():
        exact = {b: levels["exact"] for b, levels in per_base.items()}
        any_r = _first(_first(exact))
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
            for method in ("base", "baseline", "nmp", "nmp_no_prior"):
                cells = [_ms(_seeds(per_seed, method, m)) for m in METRICS]
                lines.append(f"| {base} | {LABEL[method]} | " + " | ".join(cells) + " |")
            gains = [_ms([r["gain"][m] for r in per_seed.values()]) for m in METRICS]
            lines.append(f"| {base} | **gain over matched baseline** | " + " | ".join(gains) + " |")
            no_prior = _no_prior_gap(per_seed)
            first, _ = mean_std([(r["first_drive_vs_baseline"] or {}).get("miou") for r in per_seed.values()])
            ok = no_prior >= -NO_PRIOR_MARGIN
            targets.append(
                f"- {data}, {base}: +NMP without a prior vs matched baseline {no_prior:+.2f} mIoU "
                f"(target ≥ −{NO_PRIOR_MARGIN}): **{'met' if ok else 'missed'}**; first drive (traversal 0, "
                f"intra-trip prior only) {first:+.2f}."
            )
        levels = list(_first(per_base))
        lines += [
            "",
            "mIoU by localisation error (per-traversal offset σ, plus drift and jitter; sim/localization.py):",
            "",
            "| base model | method | " + " | ".join(levels) + " |",
            "|---|---|" + "---|" * len(levels),
        ]
        for base, by_level in per_base.items():
            for method in ("baseline", "nmp"):
                row = [_ms(_seeds(by_level[lv], method)) for lv in levels]
                lines.append(f"| {base} | {LABEL[method]} | " + " | ".join(row) + " |")
            row = [_ms([r["gain"]["miou"] for r in by_level[lv].values()]) for lv in levels]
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
            cells = [_ms(_seeds(per_seed, m, group="first_drive")) for m in ("baseline", "nmp", "nmp_no_prior")]
            lines.append(f"| {base} | " + " | ".join(cells) + " |")
        curve = {b: _first(p)["by_prior_traversals"] for b, p in exact.items() if _first(p).get("by_prior_traversals")}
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
                cells = [_fmt(c[str(k)]["nmp"]["miou"]) for k in ks] + [_fmt(c.get("baseline", {}).get("miou"))]
                lines.append(f"| {base} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Targets (issue 8)", "", *targets, "", _timings(record)]
    return "\n".join(lines), targets


def _bars(record: dict[str, Any], methods: dict[str, str], title: str, path: Path) -> Path:
    """mIoU per base model and method at exact poses, one panel per dataset; error bars: std over seeds."""
    datasets = list(record["results"])
    bases = list(dict.fromkeys(b for d in datasets for b in record["results"][d]))
    fig, axes = plt.subplots(1, len(datasets), figsize=(4.2 * len(datasets), 3.8), squeeze=False, sharey=True)
    width = 0.8 / len(methods)
    for ax, data in zip(axes[0], datasets):
        for j, (method, label) in enumerate(methods.items()):
            per_base = record["results"][data]
            stats = [mean_std(_seeds(per_base[b]["exact"], method)) if b in per_base else (0.0, 0.0) for b in bases]
            xs = [i + j * width for i in range(len(bases))]
            ax.bar(xs, [m for m, _ in stats], width, yerr=[s for _, s in stats], capsize=3, label=label)
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(bases))], bases)
        ax.set_title(data)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("mIoU (%)")
    axes[0][0].legend(fontsize=7, loc="lower left")
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _plot_table1(record: dict[str, Any], folder: Path) -> list[Path]:
    methods = {m: LABEL[m] for m in ("base", "baseline", "nmp", "nmp_no_prior")}
    written = [_bars(record, methods, "Table 1: exact poses (error bars: std over seeds)", folder / "table1.png")]
    datasets = list(record["results"])
    bases = list(dict.fromkeys(b for d in datasets for b in record["results"][d]))

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for k, base in enumerate(bases):
        for data, style in zip(datasets, ("-", "--", ":")):
            levels = record["results"][data].get(base)
            if not levels:
                continue
            xs = [r["pose_error"]["offset_m"] for r in (_first(v) for v in levels.values())]
            ys = [mean_std([r["gain"]["miou"] for r in v.values()])[0] for v in levels.values()]
            ax.plot(xs, ys, style, marker="o", color=f"C{k}", label=f"{base}, {data}")
    ax.axhline(NOISE_TARGET, color="grey", lw=0.8, ls="-.", label=f"target at 0.5 m (+{NOISE_TARGET:g})")
    ax.set_xlabel("localisation error: per-traversal offset σ (m, and degrees)")
    ax.set_ylabel("+NMP − matched baseline (mIoU)")
    ax.set_title("Gain under localisation error")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    written.append(_save(fig, folder / "table1_pose_error.png"))

    main = datasets[0]
    curves = {b: _first(r["exact"]).get("by_prior_traversals") for b in bases if (r := record["results"][main].get(b))}
    if any(curves.values()):
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        for k, (base, c) in enumerate(curves.items()):
            if not c:
                continue
            xs = sorted(int(t) for t in c if t.isdigit())
            ax.plot(xs, [c[str(x)]["nmp"]["miou"] for x in xs], "-", marker="o", color=f"C{k}", label=f"{base} +NMP")
            ax.axhline(c["baseline"]["miou"], ls="--", color=f"C{k}", label=f"{base} matched baseline")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("earlier traversals replayed into the prior")
        ax.set_ylabel("mIoU (%)")
        ax.set_title(f"Same frames, growing prior ({main})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        written.append(_save(fig, folder / f"miou_vs_prior_traversals_{main}.png"))
    return written


# ---- Table 4 ---------------------------------------------------------------------------------------------


def _table4(record: dict[str, Any]) -> tuple[str, list[str]]:
    lines = _header(record, "Table 4 — intra-trip vs inter-trip prior")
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
                    f"| {base} | {label} | " + " | ".join(_ms(_seeds(per_seed, method, m)) for m in METRICS) + " |"
                )
            d, _ = mean_std([r["gain_inter_over_intra"]["miou"] for r in per_seed.values()])
            intra, _ = mean_std(
                [r["methods"]["nmp_intra"]["miou"] - r["methods"]["baseline"]["miou"] for r in per_seed.values()]
            )
            lines.append(f"| {base} | inter − intra | | | | **{d:+.2f}** |")
            targets.append(
                f"- {data}, {base}: intra-trip over matched baseline {intra:+.2f}; inter-trip over intra-trip {d:+.2f} "
                f"mIoU (target ≥ +{INTER_TARGET:g}): **{'met' if d >= INTER_TARGET else 'missed'}**."
            )
        lines.append("")
    lines += ["## Targets (issue 8)", "", *targets, ""]
    return "\n".join(lines), targets


def _plot_table4(record: dict[str, Any], folder: Path) -> list[Path]:
    methods = {"baseline": LABEL["baseline"], "nmp_intra": LABEL["nmp_intra"], "nmp": "+NMP inter-trip"}
    return [_bars(record, methods, "Table 4: intra- vs inter-trip", folder / "table4.png")]


# ---- Table 6 ---------------------------------------------------------------------------------------------

_PRESET = {
    "moving_average": "MA",
    "c2p": "C2P",
    "c2p_pe": "C2P + local PE",
    "gru": "GRU",
    "c2p_gru": "C2P + GRU",
    "nmp": "C2P + local PE + GRU",
}


def _table6(record: dict[str, Any]) -> tuple[str, list[str]]:
    lines = _header(record, "Table 6 — fusion ablation")
    lines += ["Every row: stage 2 with the same epochs, data and dropout on the same frozen encoder; exact poses.", ""]
    targets = []
    for data, per_preset in record["results"].items():
        lines += [f"## {data}", "", "| fusion | " + " | ".join(CLASSES) + " | mIoU | gain |"]
        lines.append("|---|" + "---|" * (len(CLASSES) + 2))
        first = _first(per_preset)["methods"]
        lines.append("| matched baseline | " + " | ".join(_fmt(first["baseline"][m]) for m in METRICS) + " | – |")
        for preset, r in per_preset.items():
            cells = [_fmt(r["methods"]["nmp"][m]) for m in METRICS]
            lines.append(f"| {_PRESET.get(preset, preset)} | " + " | ".join(cells) + f" | {r['gain']['miou']:+.2f} |")
        best = max(per_preset, key=lambda p: per_preset[p]["methods"]["nmp"]["miou"])
        targets.append(
            f"- {data}: best fusion {_PRESET.get(best, best)} ({per_preset[best]['methods']['nmp']['miou']:.2f}); "
            + (
                "the full model is best."
                if best == "nmp"
                else "**the full model is not the best** (see docs/training.md)."
            )
        )
        lines.append("")
    lines += ["## Findings", "", *targets, ""]
    return "\n".join(lines), targets


def _plot_table6(record: dict[str, Any], folder: Path) -> list[Path]:
    datasets = list(record["results"])
    presets = list(record["results"][datasets[0]])
    fig, ax = plt.subplots(figsize=(7.5, 4.0))
    width = 0.8 / len(datasets)
    for j, data in enumerate(datasets):
        vals = [record["results"][data][p]["gain"]["miou"] for p in presets]
        ax.bar([i + j * width for i in range(len(presets))], vals, width, label=data)
    ax.set_xticks([i + 0.4 - width / 2 for i in range(len(presets))], [_PRESET.get(p, p) for p in presets], fontsize=7)
    ax.set_ylabel("mIoU gain over matched baseline")
    ax.set_title("Table 6: fusion ablation")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return [_save(fig, folder / "table6.png")]


# ---- Table 2: vector output ------------------------------------------------------------------------------

_AP_CLASSES = ("divider", "crossing", "boundary", "mAP")


def _table2(record: dict[str, Any]) -> tuple[str, list[str]]:
    lines = _header(record, "Table 2 — vector output: Chamfer-distance AP")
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
                cells = [" / ".join(_fmt(ap[c][t]) for t in ("0.5", "1.0", "1.5")) for c in _AP_CLASSES]
                lines += [f"| {LABEL.get(method, method)} | " + " | ".join(cells) + " |"]
            lines += [""]
            gain = (res.get("gain") or {}).get("map")
            findings.append(f"- {data}, {base}: +NMP over the matched baseline {_fmt(gain)} mAP (no target set).")
    lines += ["## Findings", "", *findings, "", _timings(record)]
    return "\n".join(lines), findings


def _plot_table2(record: dict[str, Any], folder: Path) -> list[Path]:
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
    return [_save(fig, folder / "table2.png")]


# ---- Table 3: BEV range -----------------------------------------------------------------------------------


def _network(r: dict[str, Any]) -> str:
    n = r.get("network") or {}
    cell = f"{n['cell_m']:g} m cells, " if "cell_m" in n else ""
    return f"{cell}lift ×{n['lift_scale']}, decoder {n['decoder_channels']}" if n else "–"


def _table3(record: dict[str, Any]) -> tuple[str, list[str]]:
    lines = _header(record, "Table 3 — BEV range: does the prior let the car see farther?")
    rows = sorted(record["results"].items(), key=lambda kv: kv[1]["range_m"][0] * kv[1]["range_m"][1])
    bands = list(dict.fromkeys(b for _, r in rows for b in r["exact"].get("by_band", {})))
    lines += [
        "Each range its own data (GT rasterised at that range) and its own stage 1 and stage 2 of the ablation "
        f"base; seed {record['seeds'][0]}, exact poses. Bands: |x| ahead or behind, metres; *prior ≥ 5*: only "
        "frames with at least 5 earlier traversals in the prior. *Network*: the prior's cells, the geometric "
        "encoder's lift grid (× finer than the BEV) and the decoder's channels; the targets compare the rows of "
        "one network.",
        "",
        "| configuration | range (m) | network | matched baseline | +NMP | gain | "
        + " | ".join(f"{b} m base / +NMP" for b in bands)
        + " |",
        "|---" * (6 + len(bands)) + "|",
    ]
    for name, r in rows:
        m, by = r["exact"]["methods"], r["exact"].get("by_band", {})
        cells = [
            f"{_fmt(by[b]['baseline']['miou'])} / {_fmt(by[b]['nmp']['miou'])}{_band_short(b, r)}" if b in by else "–"
            for b in bands
        ]
        gain = (r["exact"].get("gain") or {}).get("miou")
        lines += [
            f"| {name} | {r['range_m'][0]:g} × {r['range_m'][1]:g} | {_network(r)} | {_fmt(m['baseline']['miou'])} "
            f"| {_fmt(m['nmp']['miou'])} | {_fmt(gain)} | " + " | ".join(cells) + " |"
        ]
    # The main row is a reference when the variants train a cheaper network (at its range: what the shrink cost);
    # it stays out of the targets even before the cheaper 60 x 30 m row is made, so they compare one network.
    main = record["results"].get("main")
    if main is not None and any(n != "main" and r.get("network") != main.get("network") for n, r in rows):
        rows = [(n, r) for n, r in rows if n != "main"]
    targets = []
    so_far = "" if record.get("complete", True) else " so far (a partial table: the rows still to run are above)"
    gains = [(r["exact"].get("gain") or {}).get("miou") for _, r in rows]
    if len(gains) > 1 and None not in gains:
        grows = all(b > a for a, b in zip(gains, gains[1:]))
        seq = " → ".join(f"{g:+.2f} ({_range(r)})" for g, (_, r) in zip(gains, rows))
        targets.append(f"- the gain grows with the range: {seq} mIoU: **{'met' if grows else 'missed'}**{so_far}.")
    # The far-band target needs a row that reaches all of its farthest band: a 102 m BEV ends 1 m into 50-80 m.
    last = bands[-1] if len(bands) > 1 else None
    whole = [
        (n, r) for n, r in rows if last and not _band_short(last, r) and last in r["exact"].get("by_band_prior", {})
    ]
    if whole:
        far_name, far = whole[-1]
        near = far["exact"].get("by_band", {})
        first = list(near)[0]
        got, want = far["exact"]["by_band_prior"][last]["nmp"]["miou"], near[first]["baseline"]["miou"]
        met = "met" if got >= want else "missed"
        # The same frames' baseline near band too: frames with >= 5 earlier traversals differ from all frames
        same = far["exact"]["by_band_prior"].get(first, {}).get("baseline", {}).get("miou")
        on_same = f"; on those same frames its {first} m band is {same:.2f}" if same is not None else ""
        targets.append(
            f"- {far_name}: +NMP in the {last} m band with ≥ 5 earlier traversals {got:.2f} against the matched "
            f"baseline's {first} m band {want:.2f} (target ≥): **{met}**{on_same}."
        )
    elif last:
        reach = _reach(rows[-1][1])
        targets.append(
            f"- +NMP in the {last} m band against the matched baseline's nearest band: **not measured** — no row "
            f"reaches the whole band (the farthest, {_range(rows[-1][1])}, ends {reach:g} m out)."
        )
    lines += ["", "## Targets (issue 13)", "", *(targets or ["- one range only: nothing to compare."]), ""]
    lines += [_timings(record)]
    return "\n".join(lines), targets or ["one range only"]


def _range(r: dict[str, Any]) -> str:
    return f"{r['range_m'][0]:g} × {r['range_m'][1]:g} m"


def _reach(r: dict[str, Any]) -> float:
    """How far ahead (and behind) the row's BEV reaches, metres."""
    return r["range_m"][0] / 2


def _band_short(band: str, r: dict[str, Any]) -> str:
    """``" (to 51 m)"`` when the row's BEV ends inside ``band`` ("50-80"), else ``""``."""
    return f" (to {_reach(r):g} m)" if _reach(r) < float(band.split("-")[1]) else ""


def _plot_table3(record: dict[str, Any], folder: Path) -> list[Path]:
    rows = sorted(record["results"].values(), key=lambda r: r["range_m"][0] * r["range_m"][1])
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for i, r in enumerate(rows):  # one colour per row: dashed, open markers for its matched baseline
        by = r["exact"].get("by_band", {})
        names = list(by)
        label, colour = f"{r['range_m'][0]:g}×{r['range_m'][1]:g} ({_network(r)})", f"C{i}"
        base = [by[b]["baseline"]["miou"] for b in names]
        ax.plot(names, base, "--", marker="o", mfc="none", color=colour, label=f"{label} baseline")
        ax.plot(names, [by[b]["nmp"]["miou"] for b in names], "-", marker="o", color=colour, label=f"{label} +NMP")
        for b in names:
            if short := _band_short(b, r):  # a band the BEV only reaches into
                ax.annotate(
                    short.strip(" ()"),
                    (b, by[b]["nmp"]["miou"]),
                    fontsize=6,
                    xytext=(4, 4),
                    textcoords="offset points",
                )
    ax.set_xlabel("distance band ahead / behind (m)")
    ax.set_ylabel("mIoU")
    ax.set_title("Table 3: BEV range")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    fig.tight_layout()
    return [_save(fig, folder / "table3.png")]


# ---- Table 7: prior resolution -------------------------------------------------------------------------


def _table7_seeds(row: dict[str, Any], method: str) -> list[float]:
    """A row's mIoU of ``method`` per stage-2 seed; the first seed's only where ``by_seed`` lacks it (older
    records), none where the record has no such method at all."""
    by_seed = row.get("by_seed") or {"0": {m: v["miou"] for m, v in row["exact"]["methods"].items()}}
    if any(method not in v for v in by_seed.values()):
        first = row["exact"]["methods"].get(method)
        return [] if first is None else [first["miou"]]
    return [v[method] for v in by_seed.values()]


def _table7_no_prior(row: dict[str, Any]) -> list[float]:
    """+NMP without a prior minus the matched baseline, per seed: issue 8's control, at this resolution."""
    no_prior, baseline = _table7_seeds(row, "nmp_no_prior"), _table7_seeds(row, "baseline")
    return [n - b for n, b in zip(no_prior, baseline)]  # a record with the first seed's only: that seed's


def _fits_budget(row: dict[str, Any]) -> bool:
    return row["storage"]["uplink_mb_per_km"] <= UPLINK_BUDGET_MB_PER_KM


def table7_choice(record: dict[str, Any]) -> str | None:
    """The configuration Table 7 picks: the best mean +NMP within the uplink budget (None: none fits).

    The budget decides which resolutions a fleet can run at all; accuracy then picks among those.
    """
    fits = {n: r for n, r in record["results"].items() if _fits_budget(r)}
    return max(fits, key=lambda n: mean_std(_table7_seeds(fits[n], "nmp"))[0], default=None)


def _table7(record: dict[str, Any]) -> tuple[str, list[str]]:
    lines = _header(record, "Table 7 — prior resolution: accuracy against storage and uplink")
    lines += [
        "Each row its own stage 1 and stage 2 on the same data (the main config's and its `[[paper.variants]]`), "
        "the ablation base, exact poses, Table 1's scored frames; mIoU over the stage-2 seeds made, the bytes of seed "
        f"{record['seeds'][0]}. Stored: every prior tile as the store keeps it "
        "(float16, zstd) over the mapped area; uplink: per traversal the changed cells of each tile as one 8-bit "
        "delta, zstd (the client's default), over the km driven (`training/evaluate_storage.py`).",
        "",
        "| configuration | prior cell (m) | seeds | matched baseline | +NMP | gain | +NMP, no prior "
        "| no prior − baseline | stored MB / km² | uplink MB / km |",
        "|---|---|---|---|---|---|---|---|---|---|",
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
            f"| {name} | {r['resolution_m']:g} | {len(nmp[name])} | {_ms(baseline[name])} | "
            f"{_ms(nmp[name])} | {_ms(gain[name])} | {_ms(no_prior[name])} | "
            f"{_ms(no_prior_gap[name])} | {_fmt(st['stored_mb_per_km2'])} | {_fmt(st['uplink_mb_per_km'])} |"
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
                f"{d_nmp:+.2f} mIoU (gain {d_gain:+.2f}) for {stored:.2f}× the storage and {uplink:.2f}× the uplink."
            )
        fits = [(n, r) for n, r in rows if _fits_budget(r)]
        over = [f"{r['resolution_m']:g} m" for n, r in rows if not _fits_budget(r)]
        verdict = f"- within the uplink budget ({UPLINK_BUDGET_MB_PER_KM:g} MB/km, issue 11): "
        verdict += ", ".join(f"{r['resolution_m']:g} m" for _, r in fits) or "none"
        verdict += f" (over it: {', '.join(over)})" if over else ""
        control = None
        if (name := table7_choice(record)) is not None:
            r = record["results"][name]
            seeds = f"{len(nmp[name])} seed" + ("s" if len(nmp[name]) > 1 else "")
            verdict += f"; of those the best +NMP is {r['resolution_m']:g} m ({_ms(nmp[name])}, {seeds})"
            verdict += ", the default." if name == "main" else f", not the default ({_ms(nmp['main'])})."
            if no_prior_gap[name]:  # the choice is on +NMP; issue 8's control is stated beside it, not folded in
                gap = mean_std(no_prior_gap[name])[0]
                met = "met" if gap >= -NO_PRIOR_MARGIN else "**missed**"
                others = ", ".join(
                    f"{o['resolution_m']:g} m {mean_std(no_prior[n])[0]:.2f}" for n, o in rows if n != name
                )
                control = (
                    f"- where there is no prior yet, {r['resolution_m']:g} m's +NMP is {gap:+.2f} mIoU against its "
                    f"own matched baseline (issue 8's target ≥ −{NO_PRIOR_MARGIN:g}: {met}); in absolute terms its "
                    f"+NMP without a prior is {mean_std(no_prior[name])[0]:.2f} ({others} at the others)."
                )
        findings += [verdict, *([control] if control else [])]
    lines += ["", "## Findings", "", *(findings or ["- one configuration only: nothing to compare."]), ""]
    lines += [_timings(record)]
    return "\n".join(lines), findings or ["one configuration only"]


def _plot_table7(record: dict[str, Any], folder: Path) -> list[Path]:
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
    return [_save(fig, folder / "table7.png")]


# ---- Table 8: the split ----------------------------------------------------------------------------------


def _table8(record: dict[str, Any]) -> tuple[str, list[str]]:
    lines = _header(record, "Table 8 — the split: geography-disjoint against naive")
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
            lines += [f"| {data} | {split} | {_fmt(m['baseline']['miou'])} | {_fmt(m['nmp']['miou'])} | {_fmt(gain)} |"]
        geo, naive = per_split["geography"]["methods"], per_split["naive"]["methods"]
        findings.append(
            f"- {data}: training on the test roads changes the matched baseline by "
            f"{naive['baseline']['miou'] - geo['baseline']['miou']:+.2f} and +NMP by "
            f"{naive['nmp']['miou'] - geo['nmp']['miou']:+.2f} mIoU (one seed each): what a split that shares roads "
            "would add to every number of the other tables."
        )
    lines += ["", "## Findings", "", *(findings or ["- no table8 variant in the config."]), "", _timings(record)]
    return "\n".join(lines), findings or ["no table8 variant"]


def _plot_table8(record: dict[str, Any], folder: Path) -> list[Path]:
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
    return [_save(fig, folder / "table8.png")]


# ---- a changing world ------------------------------------------------------------------------------------

STALE_MARGIN = 2.0  # issue 13: +NMP on the changed cells never more than 2 mIoU below the matched baseline
RECOVERY_MARGIN, RECOVERY_TRAVERSALS = 1.0, 3  # ... and within 1 mIoU of the fresh prior within 3 traversals
_CHANGE_LABEL = {"baseline": "matched baseline", "nmp": "+NMP, stale prior", "nmp_fresh": "+NMP, fresh prior"}


def _change(record: dict[str, Any]) -> tuple[str, list[str]]:
    lines = _header(record, "Table C — a world that changes (beyond the paper)")
    lines += [
        "Each area's road changes from one traversal on (a crossing painted or removed, lanes re-painted, road "
        "works; `sim/changes.py`). Scored on the changed GT cells only, by traversals since the change "
        "(0 = the first drive on the new road); seed "
        f"{record['seeds'][0]}, exact poses. *Stale*: the prior kept every earlier drive; *fresh*: the drives "
        "before the change never reached it. Agreement: % of changed cells predicted as the new road.",
        "",
    ]
    targets: list[str] = []
    for data, per_base in record["results"].items():
        for base, res in per_base.items():
            kinds = ", ".join(sorted({c["kind"] for c in res["changes"]}))
            lines += [f"## {data}, {base} ({len(res['changes'])} changed areas: {kinds})", ""]
            lines += ["| since change | " + " | ".join(f"{_CHANGE_LABEL[m]} mIoU / agreement" for m in _CHANGE_LABEL)]
            lines[-1] += " |"
            lines += ["|---" * (1 + len(_CHANGE_LABEL)) + "|"]
            rows = res["by_kind"].get("all", {})
            for j, row in rows.items():
                cells = [
                    f"{_fmt(row[m]['miou'])} / {row[m]['agreement']:.1f}" if m in row else "–" for m in _CHANGE_LABEL
                ]
                lines += [f"| {j} | " + " | ".join(cells) + " |"]
            lines += [""]
            targets += _change_targets(data, base, rows)
    lines += _change_by_kind(record)
    lines += _change_static(record)
    lines += ["## Targets (issue 13)", "", *targets, "", _timings(record)]
    return "\n".join(lines), targets


def _change_by_kind(record: dict[str, Any], since: str = "0") -> list[str]:
    """The first drive on the changed road, per kind of change: where a stale prior shows the old road."""
    lines = [
        "## By kind, first drive after the change",
        "",
        "| data | configuration | kind | areas | "
        + " | ".join(f"{_CHANGE_LABEL[m]} mIoU / agreement" for m in _CHANGE_LABEL)
        + " |",
        "|---" * (4 + len(_CHANGE_LABEL)) + "|",
    ]
    for data, per_base in record["results"].items():
        for base, res in per_base.items():
            for kind, rows in sorted(res["by_kind"].items()):
                if kind == "all" or since not in rows:
                    continue
                row = rows[since]
                areas = sum(c["kind"] == kind for c in res["changes"])
                cells = [
                    f"{_fmt(row[m]['miou'])} / {row[m]['agreement']:.1f}" if m in row else "–" for m in _CHANGE_LABEL
                ]
                lines += [f"| {data} | {base} | {kind} | {areas} | " + " | ".join(cells) + " |"]
    return [*lines, ""]


def _change_static(record: dict[str, Any]) -> list[str]:
    """Each configuration on roads that did not change (the main test areas, exact poses)."""
    lines = [
        "## On roads that did not change (main test areas, exact poses)",
        "",
        "| configuration | data | matched baseline | +NMP | gain | +NMP, no prior |",
        "|---|---|---|---|---|---|",
    ]
    seen: set[str] = set()
    for per_base in record["results"].values():
        for base, res in per_base.items():
            st = res.get("static")
            if st is None or base in seen:
                continue
            seen.add(base)
            gain = st["nmp"] - st["baseline"]
            lines += [
                f"| {base} | {st['data']} ({st['areas']}) | {_fmt(st['baseline'])} | {_fmt(st['nmp'])} | "
                f"{gain:+.2f} | {_fmt(st.get('nmp_no_prior'))} |"
            ]
    return [*lines, ""]


def _change_targets(data: str, base: str, rows: dict[str, Any]) -> list[str]:
    if not rows:
        return [f"- {data}, {base}: no frame saw a changed cell: **not measured**."]
    worst = min(rows[j]["nmp"]["miou"] - rows[j]["baseline"]["miou"] for j in rows)
    met = "**met**" if worst >= -STALE_MARGIN else "**missed**"
    out = [
        f"- {data}, {base}: stale +NMP vs matched baseline, worst {worst:+.2f} mIoU "
        f"(target ≥ −{STALE_MARGIN:g}): {met}."
    ]
    close = [int(j) for j in rows if rows[j]["nmp"]["miou"] >= rows[j]["nmp_fresh"]["miou"] - RECOVERY_MARGIN]
    first = min(close) if close else None
    met = "**met**" if first is not None and first <= RECOVERY_TRAVERSALS else "**missed**"
    seen = f"at traversal {first} after the change" if first is not None else f"not within the {len(rows)} measured"
    out.append(
        f"- {data}, {base}: stale within {RECOVERY_MARGIN:g} mIoU of the fresh prior {seen} "
        f"(target ≤ {RECOVERY_TRAVERSALS}): {met}."
    )
    return out


def _plot_change(record: dict[str, Any], folder: Path) -> list[Path]:
    panels = [(d, b, r) for d, per_base in record["results"].items() for b, r in per_base.items()]
    n = max(1, len(panels))
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.8), squeeze=False, sharey=True)  # one scale to compare
    for ax, (data, base, res) in zip(axes[0], panels):
        rows = res["by_kind"].get("all", {})
        js = [int(j) for j in rows]
        for m, label in _CHANGE_LABEL.items():
            ax.plot(js, [rows[str(j)][m]["miou"] for j in js], marker="o", label=label)
        ax.set_xticks(js)
        ax.set_xlabel("traversals since the change")
        ax.set_ylabel("mIoU on the changed cells")
        st = res.get("static")
        static = f"\nunchanged roads: +NMP {st['nmp'] - st['baseline']:+.1f} over baseline" if st else ""
        ax.set_title(f"{data}, {base}{static}", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("A world that changes", fontsize=10)
    fig.tight_layout()
    return [_save(fig, folder / "change.png")]


_TABLES = {
    "table1": (_table1, _plot_table1),
    "table2": (_table2, _plot_table2),
    "table3": (_table3, _plot_table3),
    "table4": (_table4, _plot_table4),
    "table6": (_table6, _plot_table6),
    "table7": (_table7, _plot_table7),
    "table8": (_table8, _plot_table8),
    "change": (_change, _plot_change),
}


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _timings(record: dict[str, Any]) -> str:
    rows = [f"| {k} | {v:.0f} |" for k, v in record["timings"].items()]
    return "\n".join(
        [
            "## Timings (wall clock, seconds; steps already done are not counted)",
            "",
            "| step | s |",
            "|---|---|",
            *rows,
            "",
        ]
    )


def write_table(table: str, record: dict[str, Any], folder: Path, config: Any) -> list[Path]:
    """``results.json`` (the record), ``results.md`` and the plots of one table.

    Also how a current table follows newer report code: a file is written only when its text changed.
    """
    folder.mkdir(parents=True, exist_ok=True)
    markdown, targets = _TABLES[table][0](record)
    record["targets"] = targets
    for name, text in (("results.json", json.dumps(record, indent=1, allow_nan=True)), ("results.md", markdown)):
        path = folder / name
        if not path.is_file() or path.read_text() != text:
            path.write_text(text)
    return [folder / "results.json", folder / "results.md", *_TABLES[table][1](record, folder)]


# ---- the summary the README carries --------------------------------------------------------------------

SUMMARY_BEGIN = "<!-- paper summary: written by `nmp-train paper --readme`, from results/paper; do not edit -->"
SUMMARY_END = "<!-- end of paper summary -->"
_DATA_LABEL = {"city0": "test areas", "city1-heldout": "held-out city", "berlin": "Berlin import, real roads"}


def paper_summary(records: dict[str, dict[str, Any]]) -> str:
    """The headline tables (means ± std over seeds, exact poses) and every target line, from the table records."""
    t1 = records["table1"]
    seeds = t1["seeds"]
    lines = [
        f"Made at commit `{t1['commit'][:12]}` (config `{t1['config']}` digest `{t1['config_digest']}`, code digest "
        f"`{t1['code_digest']}`); stage-2 seeds {seeds}, mean ± std; exact poses; mIoU (%) on the 0.15 m raster."
        + ("" if t1.get("complete", True) else " **Partial**: " + ", ".join(t1["missing_steps"]) + " still to run."),
        "",
        "| data | base model | base (stage 1) | matched baseline | +NMP | gain | +NMP, no prior | +NMP intra-trip |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for data, per_base in t1["results"].items():
        for base, levels in per_base.items():
            per_seed = levels["exact"]
            cells = [_ms(_seeds(per_seed, m)) for m in ("base", "baseline", "nmp")]
            cells.append(f"**{_ms([r['gain']['miou'] for r in per_seed.values()])}**")
            cells += [_ms(_seeds(per_seed, m)) for m in ("nmp_no_prior", "nmp_intra")]
            lines.append(f"| {_DATA_LABEL.get(data, data)} | {base} | " + " | ".join(cells) + " |")
    lines += ["", "Targets of issue 8 (means over the seeds):", ""]
    lines += [*t1.get("targets", []), *records.get("table4", {}).get("targets", [])]
    t6 = records.get("table6")
    if t6:
        datasets = list(t6["results"])
        lines += [
            "",
            f"Fusion ablation (Table 6), {t6['config']} seed {seeds[0]}, same budget each; gain in mIoU over the "
            "matched baseline:",
            "",
            "| fusion | " + " | ".join(_DATA_LABEL.get(d, d) for d in datasets) + " |",
            "|---|" + "---|" * len(datasets),
        ]
        for preset in _first(t6["results"]):
            cells = [f"{t6['results'][d][preset]['gain']['miou']:+.2f}" for d in datasets if preset in t6["results"][d]]
            lines.append(f"| {_PRESET.get(preset, preset)} | " + " | ".join(cells) + " |")
        lines += ["", *t6.get("targets", [])]
    return "\n".join(lines) + "\n"


def splice_summary(text: str, summary: str) -> str:
    """``text`` (a README) with the block between the summary markers replaced by ``summary``."""
    begin, end = text.find(SUMMARY_BEGIN), text.find(SUMMARY_END)
    if begin < 0 or end < begin:
        raise ValueError(f"no summary block: the file needs the lines {SUMMARY_BEGIN!r} and {SUMMARY_END!r}")
    return text[: begin + len(SUMMARY_BEGIN)] + "\n" + summary + text[end:]


def evaluation_markdown(results: dict[str, dict[str, Any]], title: str) -> str:
    """One evaluation (``{level: results}`` of :func:`training.evaluate.evaluate_models`) as a Markdown table."""
    lines = [f"# {title}", "", "| pose error | method | " + " | ".join(CLASSES) + " | mIoU |"]
    lines.append("|---|---|" + "---|" * (len(CLASSES) + 1))
    for level, r in results.items():
        for method, s in r["methods"].items():
            lines.append(f"| {level} | {LABEL[method]} | " + " | ".join(_fmt(s[m]) for m in METRICS) + " |")
        lines.append(f"| {level} | gain over matched baseline | | | | **{r['gain']['miou']:+.2f}** |")
    return "\n".join(lines) + "\n"


def _no_prior_limitation(table1: dict[str, Any]) -> list[str]:
    """Where no prior exists yet: +NMP against its matched baseline over Table 1's rows (issue 8's control)."""
    gaps = {
        f"{data} {base}": _no_prior_gap(levels["exact"])
        for data, per_base in table1["results"].items()
        for base, levels in per_base.items()
    }
    if not gaps:
        return []
    lo, hi = min(gaps.values()), max(gaps.values())
    where = "On a road with no prior yet (unmapped, or while the tile service is out),"
    if lo >= -NO_PRIOR_MARGIN:
        return [f"- {where} +NMP is within {NO_PRIOR_MARGIN:g} mIoU of its matched baseline ({lo:+.2f} to {hi:+.2f})."]
    worst = min(gaps, key=gaps.get)
    return [
        f"- {where} +NMP is {lo:+.2f} to {hi:+.2f} mIoU against its matched baseline (mean over the seeds, Table 1; "
        f"worst: {worst}): there the `*-baseline.pt` of the same base sees slightly better."
    ]


def write_model_card(path: Path, *, config: Any, table1: dict[str, Any], shipped: dict[str, str]) -> None:
    """``MODEL_CARD.md`` next to the shipped checkpoints: what they are, how made, how good, where not to trust."""
    gen = config.data.generate
    lines = [
        "# Model card: shipped NMP checkpoints",
        "",
        f"Trained by `make paper` (`{table1['command']}`, experiment `{config.name}`) at commit "
        f"`{table1['commit']}` (config digest `{table1['config_digest']}`, code digest `{table1['code_digest']}`). "
        f"The files are the first stage-2 seed ({config.paper.seeds[0]}) of results/paper/table1.",
        "",
        "## Files",
        "",
        "| file | what | load with |",
        "|---|---|---|",
        *(f"| `{name}` | {what} | `model.load_checkpoint(path)` |" for name, what in shipped.items()),
        "",
        "`nmp.pt` is what `model.default_model()` and the client load by default.",
        "",
        "## Architecture",
        "",
        f"BEV {config.model.bev_x_range[1] - config.model.bev_x_range[0]:g} m × "
        f"{config.model.bev_y_range[1] - config.model.bev_y_range[0]:g} m at {config.model.resolution_m} m per cell "
        f"(the prior map's resolution), decoded {config.model.gt_scale}× finer; C = {config.model.channels}; fusion "
        f"`{config.model.nmp_preset}` (PE + C2P {config.model.c2p_dim}-d, {config.model.c2p_heads} heads, "
        f"{config.model.c2p_window}×{config.model.c2p_window} windows + ConvGRU)"
        + ("; a learned 'no prior' state for empty cells." if config.model.empty_state else "."),
        "",
        *(f"- `{b.name}`: encoder `{b.encoder}` {json.dumps(b.encoder_kwargs)}" for b in config.bases),
        "",
        "## Training data",
        "",
        f"Simulated (`nmp-sim dataset`): `{config.data.path}`"
        + (
            f", world `{gen.world}`, {gen.areas} areas × {gen.traversals} traversals of {gen.scene_seconds:g} s at "
            f"2 Hz, images {gen.height}×{gen.width}, mixed weather (clear/rain/night/night-rain), traffic."
            if gen
            else "."
        ),
        f"Stage 1: single frames of the train areas, {config.stage1.epochs} epochs. Stage 2 (matched baseline and "
        f"+NMP alike): the encoder frozen, {config.stage2.epochs} epochs over each train area's traversals in time "
        f"order, {config.stage2.current_dropout:.0%} of BEV blocks of the current features dropped, "
        f"{config.stage2.prior_dropout:.0%} of traversals driven without a prior; the prior detached, reset every "
        "epoch.",
        "",
        "## Evaluation",
        "",
        "See results/paper/table1/results.md (all datasets, seeds, localisation error levels). Exact poses, "
        "first seed:",
        "",
        "| data | base model | method | mIoU |",
        "|---|---|---|---|",
    ]
    seed = str(config.paper.seeds[0])
    for data, per_base in table1["results"].items():
        for base, levels in per_base.items():
            r = levels["exact"][seed]
            for method in ("base", "baseline", "nmp", "nmp_no_prior"):
                lines.append(f"| {data} | {base} | {LABEL[method]} | {_fmt(r['methods'][method]['miou'])} |")
    lines += [
        "",
        "## Limitations",
        "",
        *_no_prior_limitation(table1),
        "- Trained and tested on simulated cameras only (procedural and SUMO/OSM road geometry, a ray-cast "
        "renderer). Real images look different; expect a large domain gap.",
        "- Small CPU-sized networks; absolute IoU is not comparable with published nuScenes numbers.",
        "- A neural prior means something only to the model that wrote it: a map layer names its model, and "
        "these files refuse a layer written by another.",
        "",
    ]
    path.write_text("\n".join(lines))
