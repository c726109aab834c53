"""Table 3 — BEV range: the main range against its variants (their own data and runs), mIoU per distance
band ahead/behind, and with ≥ 5 earlier traversals in the prior."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from nmp.training.report import fmt, header, plt, save, timings
from nmp.training.tables import Table, register_table

if TYPE_CHECKING:
    from nmp.training.pipeline import Pipeline


def _network(r: dict[str, Any]) -> str:
    n = r.get("network") or {}
    cell = f"{n['cell_m']:g} m cells, " if "cell_m" in n else ""
    return f"{cell}lift ×{n['lift_scale']}, decoder {n['decoder_channels']}" if n else "–"


@register_table
class Table3(Table):
    name = "table3"
    order = 80
    first_seed_only = True
    variants = "BEV range"

    def rows(self, pipeline: Pipeline) -> dict[str, Any]:
        """``{configuration: {"range_m", "exact"}}``: the main BEV range and its ``table3`` variants, ablation base.

        Each variant renders its own data with the GT at its range and trains its own stage 1 and stage 2.
        """
        out: dict[str, Any] = {}
        for name, pipe, base, res in pipeline.configurations(self.name):
            if res is not None:
                m = pipe.config.model
                x, y = m.bev_x_range, m.bev_y_range
                network = {
                    "cell_m": m.resolution_m,
                    "lift_scale": base.encoder_kwargs.get("lift_scale", 1),
                    "decoder_channels": m.decoder_channels,
                }
                out[name] = {"range_m": [x[1] - x[0], y[1] - y[0]], "network": network, "exact": res["exact"]}
        return out

    def markdown(self, record: dict[str, Any]) -> tuple[str, list[str]]:
        lines = header(record, "Table 3 — BEV range: does the prior let the car see farther?")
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
                f"{fmt(by[b]['baseline']['miou'])} / {fmt(by[b]['nmp']['miou'])}{_band_short(b, r)}" if b in by else "–"
                for b in bands
            ]
            gain = (r["exact"].get("gain") or {}).get("miou")
            lines += [
                f"| {name} | {r['range_m'][0]:g} × {r['range_m'][1]:g} | {_network(r)} | {fmt(m['baseline']['miou'])} "
                f"| {fmt(m['nmp']['miou'])} | {fmt(gain)} | " + " | ".join(cells) + " |"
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
        lines += ["", "## Targets", "", *(targets or ["- one range only: nothing to compare."]), ""]
        lines += [timings(record)]
        return "\n".join(lines), targets or ["one range only"]

    def plots(self, record: dict[str, Any], folder: Path) -> list[Path]:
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
        return [save(fig, folder / "table3.png")]


def _range(r: dict[str, Any]) -> str:
    return f"{r['range_m'][0]:g} × {r['range_m'][1]:g} m"


def _reach(r: dict[str, Any]) -> float:
    """How far ahead (and behind) the row's BEV reaches, metres."""
    return r["range_m"][0] / 2


def _band_short(band: str, r: dict[str, Any]) -> str:
    """``" (to 51 m)"`` when the row's BEV ends inside ``band`` ("50-80"), else ``""``."""
    return f" (to {_reach(r):g} m)" if _reach(r) < float(band.split("-")[1]) else ""
