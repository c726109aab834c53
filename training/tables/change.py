"""Table C — a world that changes (beyond the paper): matched baseline, +NMP with the stale prior and with a
fresh one, on the changed cells by traversals since the change (training/evaluate_change.py)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from nmp.sim.localization import PoseError
from nmp.training.config import DataSpec, ExperimentConfig
from nmp.training.evaluate_change import evaluate_change
from nmp.training.report import fmt, header, plt, save, timings
from nmp.training.tables import Table, register_table

if TYPE_CHECKING:
    from nmp.training.pipeline import Pipeline


# The stale-prior targets (for the default model): +NMP on the changed cells never more than 2 mIoU below
# the matched baseline, within 1 mIoU of the fresh prior within 2 traversals, and on roads that did not change at
# most 1 mIoU below +NMP before the confidence blend — UNCHANGED_REFERENCE: each base's +NMP on city0's test areas
# (exact poses, seed 0) in results/paper/change at commit ab869f6 (code digest 2c8a6335038501aa).
STALE_MARGIN = 2.0
RECOVERY_MARGIN, RECOVERY_TRAVERSALS = 1.0, 2
UNCHANGED_REFERENCE, UNCHANGED_MARGIN = {"geometric": 69.40, "lss": 63.90}, 1.0
# The change variant that is the default less its change handling (no evidence channel, no trust gate): the
# matched reference of that target, as the reference above is not (it predates the fusion Table 6 picks).
WITHOUT_CHANGE_HANDLING = "no-confidence"
_CHANGE_LABEL = {"baseline": "matched baseline", "nmp": "+NMP, stale prior", "nmp_fresh": "+NMP, fresh prior"}


def validation_changing(cfg: ExperimentConfig) -> set[str]:
    """The changing datasets that are validation sets: a ``[[train_also]]`` network rendered again, with changes,
    and scored on the held-out areas of the same geography split — the areas its unchanged twin keeps out of
    training — or an ``[[eval.validation]]`` network rendered again with changes, scored on the same areas.  The
    change training is chosen on them; every other changing dataset is a test set."""

    def twin(data: DataSpec, of: DataSpec, areas: str) -> bool:
        mine = data.generate
        return (
            of.generate is not None
            and data.areas == areas
            and of.generate.model_copy(update={"changes": mine.changes}) == mine
        )

    return {
        data.name
        for data in cfg.eval.changing
        if data.generate is not None
        and (
            any(twin(data, t, "test") for t in cfg.train_also)
            or any(twin(data, v, v.areas) for v in cfg.eval.validation)
        )
    }


def change_candidate(main: ExperimentConfig, variant: ExperimentConfig) -> bool:
    """Whether ``variant`` is one answer to "how to train for a road that changes": the main config with another
    ``stage2.stale_prior``, training drives of a city that changes (the main data rendered again with
    ``changes``), or both, and nothing else changed (a longer stage 1, say, answers another question)."""
    same_stage2 = variant.stage2.model_copy(update={"stale_prior": main.stage2.stale_prior}) == main.stage2
    mine, theirs = main.data.generate, variant.data.generate
    same_data = variant.data == main.data or (
        variant.data.areas == main.data.areas
        and mine is not None
        and theirs is not None
        and theirs.model_copy(update={"changes": mine.changes}) == mine
    )
    return same_stage2 and same_data and variant.model == main.model and variant.stage1 == main.stage1


def training_changes(config: ExperimentConfig) -> list[str]:
    """The kinds of change the training drives of ``config``'s main data hold (empty: a city that never changes)."""
    g = config.data.generate
    return [c.kind for c in g.changes] if g is not None else []


def _variant_label(base: str, main: ExperimentConfig, variant: ExperimentConfig) -> str:
    """A variant's configuration in the table: ``"<base> (<variant>)"``."""
    return f"{base} ({variant.name.removeprefix(main.name + '-')})"


def _worst_stale(res: dict[str, Any]) -> float | None:
    """Stale +NMP minus the matched baseline on the changed cells, at its worst traversal since the change."""
    rows = res["by_kind"].get("all", {})
    return min((r["nmp"]["miou"] - r["baseline"]["miou"] for r in rows.values()), default=None)


def change_choice(record: dict[str, Any]) -> str | None:
    """The change-training configuration the change table picks, on the validation sets only (None: none made).

    Eligible: never more than ``STALE_MARGIN`` below the matched baseline on the changed cells of any changing
    validation set (the stale-prior target).  Among those, the best +NMP on the unchanged validation sets (what
    doubting the map costs); when none is eligible, the one closest to the target.
    """
    worst: dict[str, list[float]] = {}
    static: dict[str, float] = {}
    for per_config in record["results"].values():
        for name, res in per_config.items():
            if not res.get("validation") or (w := _worst_stale(res)) is None:
                continue
            worst.setdefault(name, []).append(w)
            sets = res["static_validation"].values()
            static[name] = sum(s["nmp"] for s in sets) / len(sets)
    if not worst:
        return None
    eligible = [n for n, ws in worst.items() if min(ws) >= -STALE_MARGIN]
    if eligible:
        return max(eligible, key=static.__getitem__)
    return max(worst, key=lambda n: min(worst[n]))


@register_table
class Change(Table):
    name = "change"
    order = 7
    first_seed_only = True
    variants = "changing world"

    def evaluate(self, models, dataset, cache, refs, scored, *, threshold: float, progress: bool, desc: str) -> Any:
        return evaluate_change(models, dataset, cache, refs, threshold=threshold, progress=progress, desc=desc)

    def rows(self, pipeline: Pipeline) -> dict[str, Any]:
        """``{dataset: {configuration: results}}``: each base's +NMP and matched baseline of the first seed.

        The ablation base comes first, then its ``change`` variants (``"<base> (<variant>)"``: the same
        changing data, other training), then the other bases. Each also has ``static``: its exact-pose mIoU
        on the main test areas, where no road changed (what teaching a model to doubt its map costs there).
        """
        cfg = pipeline.config
        seed = cfg.paper.seeds[0]
        out: dict[str, Any] = {}
        bases = sorted(cfg.bases, key=lambda b: b.name != cfg.paper.ablation_base)
        validation = validation_changing(cfg)
        for data in cfg.eval.changing:
            if data.name in validation:
                out[data.name] = self._validation_rows(pipeline, data)
                continue
            for base in bases:
                runs = [(base.name, pipeline)]
                if base.name == cfg.paper.ablation_base:
                    runs += [
                        (_variant_label(base.name, cfg, p.config), p) for p in pipeline.variant_pipelines(self.name)
                    ]
                for label, pipe in runs:
                    vc = pipe.config
                    res = pipe.evaluate_more(self.name, vc.base(base.name), vc.model.nmp_preset, seed, data)
                    # the price on roads that did not change: the main test areas (Table 1's step for the main runs)
                    main = pipe is pipeline
                    static = pipe.evaluate(
                        vc.base(base.name),
                        vc.model.nmp_preset,
                        seed,
                        cfg.data,  # the main data, for a variant trained on other data too
                        pipeline.levels if main else [PoseError()],
                        pipeline.controlled(cfg.data, seed) if main else False,
                    )
                    if not main:
                        pipeline.absorb(pipe)
                    if res is not None and static is not None:
                        out.setdefault(data.name, {})[label] = {
                            **res,
                            "static": self._static(static["exact"], cfg.data),
                        }
        return out

    @staticmethod
    def _validation_rows(pipeline: Pipeline, data: DataSpec) -> dict[str, Any]:
        """A changing validation set: the ablation base's change-training candidates (the main config and the
        variants that differ from it only in ``stage2.stale_prior`` or in changes in the training drives), each
        with its exact-pose mIoU on the unchanged validation sets as ``static_validation`` — the two sides of the
        choice, both off the test areas."""
        cfg = pipeline.config
        seed = cfg.paper.seeds[0]
        base = cfg.base(cfg.paper.ablation_base)
        out: dict[str, Any] = {}
        runs = [(base.name, pipeline)] + [
            (_variant_label(base.name, cfg, p.config), p)
            for p in pipeline.variant_pipelines("change")
            if change_candidate(cfg, p.config)
        ]
        for label, pipe in runs:
            vc = pipe.config
            res = pipe.evaluate_more("change", vc.base(base.name), vc.model.nmp_preset, seed, data)
            static = {
                name: {m: r["exact"]["methods"][m]["miou"] for m in ("baseline", "nmp")}
                for name, r in pipe.validation_step(vc.base(base.name), seed).items()
            }
            if pipe is not pipeline:
                pipeline.absorb(pipe)
            if res is not None and static:
                out[label] = {
                    **res,
                    "validation": True,
                    "stale_prior": vc.stage2.stale_prior,
                    "training_changes": training_changes(vc),
                    "static_validation": static,
                }
        return out

    @staticmethod
    def _static(exact: dict[str, Any], data: DataSpec) -> dict[str, Any]:
        """An exact-pose evaluation in brief: the data and each method's mIoU."""
        return {"data": data.name, "areas": data.areas, **{m: r["miou"] for m, r in exact["methods"].items()}}

    def markdown(self, record: dict[str, Any]) -> tuple[str, list[str]]:
        lines = header(record, "Table C — a world that changes (beyond the paper)")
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
                role = "validation set, " if res.get("validation") else ""
                lines += [f"## {data}, {base} ({role}{len(res['changes'])} changed areas: {kinds})", ""]
                lines += [
                    "| since change | " + " | ".join(f"{_CHANGE_LABEL[m]} mIoU / agreement" for m in _CHANGE_LABEL)
                ]
                lines[-1] += " |"
                lines += ["|---" * (1 + len(_CHANGE_LABEL)) + "|"]
                rows = res["by_kind"].get("all", {})
                for j, row in rows.items():
                    cells = [
                        f"{fmt(row[m]['miou'])} / {row[m]['agreement']:.1f}" if m in row else "–" for m in _CHANGE_LABEL
                    ]
                    lines += [f"| {j} | " + " | ".join(cells) + " |"]
                lines += [""]
                if not res.get("validation"):  # a validation set chooses; the targets are the test sets'
                    without = per_base.get(f"{base} ({WITHOUT_CHANGE_HANDLING})", {}).get("static")
                    targets += _change_targets(data, base, rows, res.get("static"), without)
        choice, findings = _change_choice_lines(record)
        lines += _change_by_kind(record)
        lines += _change_static(record)
        lines += choice
        targets = findings + targets
        lines += ["## Targets", "", *targets, "", timings(record)]
        return "\n".join(lines), targets

    def plots(self, record: dict[str, Any], folder: Path) -> list[Path]:
        # a row per data set, a column per configuration: along a row the configurations share a scale
        datas = list(record["results"]) or ["(none)"]
        configs = list(dict.fromkeys(b for per_base in record["results"].values() for b in per_base)) or ["(none)"]
        fig, axes = plt.subplots(
            len(datas), len(configs), figsize=(4.2 * len(configs), 3.4 * len(datas)), squeeze=False, sharey="row"
        )
        for i, data in enumerate(datas):
            for k, base in enumerate(configs):
                ax, res = axes[i][k], record["results"].get(data, {}).get(base)
                if res is None:
                    ax.axis("off")
                    continue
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
        return [save(fig, folder / "change.png")]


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
                    f"{fmt(row[m]['miou'])} / {row[m]['agreement']:.1f}" if m in row else "–" for m in _CHANGE_LABEL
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
                f"| {base} | {st['data']} ({st['areas']}) | {fmt(st['baseline'])} | {fmt(st['nmp'])} | "
                f"{gain:+.2f} | {fmt(st.get('nmp_no_prior'))} |"
            ]
    return [*lines, ""]


def _change_choice_lines(record: dict[str, Any]) -> tuple[list[str], list[str]]:
    """The change-training choice: each candidate on the changing validation sets and the unchanged ones, and the
    finding (which stale-prior fraction and training drives, and whether the paper config trains with them)."""
    rows = [(d, n, r) for d, per in record["results"].items() for n, r in per.items() if r.get("validation")]
    if not rows:
        return [], []
    lines = [
        "## The change-training choice (validation sets only)",
        "",
        "Made on the changing validation sets (a real network trained on, changed, its held-out areas) and the "
        "unchanged validation sets, never on a test set: eligible where stale +NMP stays within "
        f"{STALE_MARGIN:g} mIoU of the matched baseline on the changed cells; of those, the best +NMP on the "
        "unchanged validation sets.",
        "",
        "| changing validation set | configuration | stale_prior | changes in training | stale − baseline, worst | "
        "unchanged validation: +NMP (mean) |",
        "|---|---|---|---|---|---|",
    ]
    for data, name, res in rows:
        static = [s["nmp"] for s in res["static_validation"].values()]
        lines += [
            f"| {data} | {name} | {res['stale_prior']:g} | {_kinds(res)} | {fmt(_worst_stale(res))} | "
            f"{fmt(sum(static) / len(static))} |"
        ]
    choice = change_choice(record)
    if choice is None:
        return [*lines, ""], ["- the change-training choice: no validation result yet."]
    chosen = next(r for _, n, r in rows if n == choice)
    main = next((r for _, n, r in rows if "(" not in n), None)  # the main config's label is the bare base name
    follows = main is not None and all(
        main.get(k, []) == chosen.get(k, []) for k in ("stale_prior", "training_changes")
    )
    finding = (
        f"- the change-training choice, on the validation sets: stale_prior {chosen['stale_prior']:g}, changes in "
        f"training: {_kinds(chosen)} ({choice}); the paper config "
        f"{'follows it' if follows else 'does **not** follow it yet'}."
    )
    return [*lines, ""], [finding]


def _kinds(res: dict[str, Any]) -> str:
    """The training drives' kinds of change in a validation row ("none": a city that never changes)."""
    return ", ".join(res.get("training_changes", [])) or "none"


def _change_targets(
    data: str,
    base: str,
    rows: dict[str, Any],
    static: dict[str, Any] | None = None,
    without: dict[str, Any] | None = None,
) -> list[str]:
    if not rows:
        return [f"- {data}, {base}: no frame saw a changed cell: **not measured**."]
    out = []
    if static is not None and base in UNCHANGED_REFERENCE:  # a default model (a variant's label carries its name)
        ref = UNCHANGED_REFERENCE[base]
        met = "**met**" if static["nmp"] >= ref - UNCHANGED_MARGIN else "**missed**"
        out.append(
            f"- {static['data']}, {base}: +NMP on roads that did not change {static['nmp']:.2f} against "
            f"{ref:.2f} before the confidence blend (target ≥ −{UNCHANGED_MARGIN:g}): {met}."
        )
    if static is not None and without is not None:  # the matched side of the same target: one switch apart
        cost = without["nmp"] - static["nmp"]
        met = "**met**" if cost <= UNCHANGED_MARGIN else "**missed**"
        out.append(
            f"- {static['data']}, {base}: what the change handling costs on roads that did not change, against the "
            f"same model without it ({WITHOUT_CHANGE_HANDLING}, {without['nmp']:.2f}): {cost:.2f} mIoU "
            f"(target ≤ {UNCHANGED_MARGIN:g}): {met}."
        )
    worst = min(rows[j]["nmp"]["miou"] - rows[j]["baseline"]["miou"] for j in rows)
    met = "**met**" if worst >= -STALE_MARGIN else "**missed**"
    out.append(
        f"- {data}, {base}: stale +NMP vs matched baseline, worst {worst:+.2f} mIoU "
        f"(target ≥ −{STALE_MARGIN:g}): {met}."
    )
    close = [int(j) for j in rows if rows[j]["nmp"]["miou"] >= rows[j]["nmp_fresh"]["miou"] - RECOVERY_MARGIN]
    first = min(close) if close else None
    met = "**met**" if first is not None and first <= RECOVERY_TRAVERSALS else "**missed**"
    seen = f"at traversal {first} after the change" if first is not None else f"not within the {len(rows)} measured"
    out.append(
        f"- {data}, {base}: stale within {RECOVERY_MARGIN:g} mIoU of the fresh prior {seen} "
        f"(target ≤ {RECOVERY_TRAVERSALS}): {met}."
    )
    return out
