"""paper_tables.md: the record's gaps, the headline tables, the paired differences, the ablations,
the prior's part, the actor alone, the model's diagnostics and the mean return per epoch, in
markdown; and the number formats every text of the report shares."""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Sequence

from .logs import ModeData
from .variants import BASELINES, IPK, LAST, MODEL_COLUMNS, NON_LEARNERS, label, order_key


def epoch_range(epochs: Sequence[int]) -> str:
    if not epochs:
        return "none"
    lo, hi = epochs[0], epochs[-1]
    text = f"{lo}–{hi}" if hi != lo else f"{lo}"
    return text if len(epochs) == hi - lo + 1 else f"{text} ({len(epochs)} epochs)"


def num(v: Any, digits: int = 1, signed: bool = False) -> str:
    if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
        return "–"
    if float(f"{v:.{digits}f}") == 0.0:
        v = 0.0  # no "−0.0"
    text = f"{v:+.{digits}f}" if signed and v else f"{v:.{digits}f}"
    return text.replace("-", "−")


def ci_text(d: Mapping[str, Any] | None, key: str = "mean", digits: int = 1, signed: bool = False) -> str:
    if not d or not math.isfinite(d.get(key, math.nan)):
        return "–"
    return f"{num(d[key], digits, signed)} [{num(d['low'], digits, signed)}, {num(d['high'], digits, signed)}]"


def ahead_text(d: Mapping[str, Any] | None) -> str:
    return f"{d['ahead']} of {d['n']}" if d and d["n"] else "–"


def table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
        *("| " + " | ".join(r) + " |" for r in rows),
    ]


def epoch_note(md: ModeData) -> str:
    note = f"common epochs {epoch_range(md.epochs)} (the epochs every seed of every variant logged)"
    if md.beyond:
        short = [k for k in md.variants if k not in md.beyond]
        if len(md.beyond) <= len(short) or not short:
            past = ", ".join(f"`{k}` to epoch {e}" for k, e in md.beyond.items())
        else:  # most ran longer: name the ones that stopped early
            past = (
                ", ".join(f"`{k}`" for k in short) + f" logged fewer epochs; the other {len(md.beyond)} "
                f"variants ran to epoch {max(md.beyond.values())}"
            )
        note += f"; later epochs are left out of every statistic ({past})"
    return note


def _short_text(seeds: Mapping[str, Mapping[str, int]]) -> str:
    """Seeds short of the run's epochs, those cut alike named together."""
    alike: dict[tuple[int, int], list[str]] = {}
    for k, x in seeds.items():
        alike.setdefault((x["last"], x["missing"]), []).append(k)
    return ", ".join(
        f"seed{'s' * (len(ks) > 1)} {', '.join(ks)} (to epoch {last}, {missing} missing)"
        for (last, missing), ks in alike.items()
    )


def record_lines(r: Mapping[str, Any]) -> list[str]:
    """Markdown bullets: what one mode's record holds and lacks (`record`)."""
    if r["complete"]:
        return [
            f"- Record complete: {len(r['present'])} variants, seeds {', '.join(map(str, r['seeds']))}, "
            f"epochs 1–{r['epochs']}."
        ]
    lines = [
        f"- **Record incomplete**; the statistics use what is there. Present: {len(r['present'])} variants, "
        f"seeds {', '.join(map(str, r['seeds'])) or 'none'}; the run's epochs: 1–{r['epochs']}."
    ]
    if r["missing_variants"]:
        lines.append(
            "- Missing variants (no readable seed): " + ", ".join(f"`{v}`" for v in r["missing_variants"]) + "."
        )
    if r["missing_seeds"]:
        lines.append(
            "- Missing seeds: "
            + "; ".join(f"`{v}` {', '.join(map(str, ks))}" for v, ks in r["missing_seeds"].items())
            + "."
        )
    if r["short"]:
        lines.append(
            f"- Seeds short of epoch {r['epochs']}: "
            + "; ".join(f"`{v}` {_short_text(seeds)}" for v, seeds in r["short"].items())
            + "."
        )
    if r["unreadable"]:
        lines.append("- No readable epoch in: " + ", ".join(r["unreadable"]) + ".")
    return lines


def cell(d: Mapping[str, Any] | None) -> str:
    """A paired difference: mean [95% CI] (seeds ahead)."""
    return "–" if not d or not d["n"] else f"{ci_text(d, signed=True)} ({ahead_text(d)})"


def lead_text(lead_: Mapping[str, Any], other: str = "X") -> str:
    """When IPK-MBPO's lead ends, in words (see `lead`)."""
    behind = f"; {other} ahead from epoch {lead_['behind_from']}" if lead_["behind_from"] is not None else ""
    if lead_["never_ahead"]:
        return "never ahead" + behind
    ahead = f"ahead at {len(lead_['ahead_epochs'])} of {lead_['n_epochs']} epochs"
    if lead_["ends"] is None:
        return f"ahead at the last epoch ({ahead})"
    return f"ends at epoch {lead_['ends']} ({ahead}, last at epoch {lead_['ahead_epochs'][-1]}){behind}"


def reach_text(r: Mapping[str, Any] | None) -> str:
    if not r:
        return "–"
    return f"{'never' if r['epoch'] is None else r['epoch']} ({r['reached']} of {r['n']} seeds)"


def _the(key: str) -> str:
    return ("the " if key in NON_LEARNERS or key.endswith(".prior") else "") + label(key)


def side_by_side(md: ModeData, s: Mapping[str, Any]) -> list[str]:
    """IPK-MBPO minus each baseline, H̄=−2 and H̄=−4 side by side."""
    by = {(c["a"], c["baseline"]): c for c in s["paired"].values()}
    ipks = [ipk for ipk, _ in IPK if ipk in md.variants]
    if not by or not ipks:
        return []
    win, all_ = epoch_range(md.window), epoch_range(md.epochs)
    header = ["X"]
    for ipk in ipks:
        te = label(ipk).partition("(")[2].rstrip(")") or "H̄=−2"
        header += [f"all epochs {all_} (AUC), {te}", f"last {len(md.window)} ({win}), {te}", f"lead ends, {te}"]
    rows = []
    for base in BASELINES:
        if not any((ipk, base) in by for ipk in ipks):
            continue
        row = [" / ".join(dict.fromkeys(label(by[(ipk, base)]["b"]) for ipk in ipks if (ipk, base) in by))]
        for ipk in ipks:
            c = by.get((ipk, base))
            row += (
                ["–"] * 3
                if c is None
                else [cell(c["all_epochs"]), cell(c["window"]), lead_text(c["lead"], label(c["b"]))]
            )
        rows.append(row)
    return [
        f"### IPK-MBPO minus X ({md.label}): deterministic evaluation return, mean over seeds of the per-seed "
        f"difference [95% CI] (seeds ahead); positive = IPK-MBPO better",
        "",
        *table(header, rows),
        "",
    ]


def variant_table(md: ModeData, s: Mapping[str, Any], keys: Sequence[str]) -> list[str]:
    """Each series' return (all epochs = its AUC per epoch, and the last window), IQM, completion
    rate, waypoints and when it reaches the basic controller's and the prior's level."""
    win = f"epochs {epoch_range(md.window)}"
    lv = s.get("levels", {})
    rows = []
    for key in keys:
        r = s["headline"][key]
        iq = r["iqm_window"]
        iq_text = "–" if not iq or not iq["n"] else f"{ci_text({'mean': iq['iqm'], **iq})} ({iq['episodes']} ep.)"
        rows.append(
            [
                label(key),
                f"`{key}`",
                ci_text(r["return_all"]),
                ci_text(r["return_window"]),
                iq_text,
                num(r["completion_rate_all"], 2),
                num(r["completion_rate_window"], 2),
                num(r["waypoints_window"], 1),
                reach_text(r["reach"].get("basic")),
                reach_text(r["reach"].get("prior")),
                str(r["n_seeds"]),
            ]
        )
    return table(
        [
            "variant",
            "name",
            f"mean return (AUC per epoch), epochs {epoch_range(md.epochs)}",
            f"mean return, {win}",
            f"IQM return, {win}",
            f"completion rate, epochs {epoch_range(md.epochs)}",
            f"completion rate, {win}",
            f"waypoints, {win}",
            f"reaches basic's level ({num(lv.get('basic'))}) at epoch",
            f"reaches the prior's level ({num(lv.get('prior'))}) at epoch",
            "n seeds",
        ],
        rows,
    ) + [""]


def paired_table(md: ModeData, comps: Iterable[Mapping[str, Any]]) -> list[str]:
    rows = [[c["label"], cell(c["window"]), cell(c["all_epochs"]), lead_text(c["lead"], label(c["b"]))] for c in comps]
    header = [
        "comparison",
        f"difference, epochs {epoch_range(md.window)} [95% CI] (seeds ahead)",
        f"difference, epochs {epoch_range(md.epochs)} (AUC) [95% CI] (seeds ahead)",
        "lead ends",
    ]
    return table(header, rows) + [""] if rows else []


def _every(epochs: Sequence[int]) -> list[int]:
    """Every epoch, or every 5th (and the first and last) when there are more than 30."""
    if len(epochs) <= 30:
        return list(epochs)
    return [e for i, e in enumerate(epochs) if i == 0 or e % 5 == 0 or i == len(epochs) - 1]


def by_epoch_table(md: ModeData, comps: Sequence[Mapping[str, Any]]) -> list[str]:
    """The paired differences at each epoch alone (the rows `lead` reads)."""
    rows = [[str(e)] + [cell(c["by_epoch"].get(str(e))) for c in comps] for e in _every(md.epochs)]
    return table(["epoch"] + [c["label"] for c in comps], rows) + [""] if comps else []


def means_table(md: ModeData, means: Mapping[str, Any], digits: int = 1) -> list[str]:
    keys = list(means)
    if not keys:
        return []
    rows = [[str(e)] + [num(means[k]["by_epoch"][str(e)], digits) for k in keys] for e in md.epochs]
    rows.append(["**mean**"] + [f"**{num(means[k]['mean'], digits)}**" for k in keys])
    return table(["epoch"] + [label(k) for k in keys], rows) + [""]


def definitions(md: ModeData) -> str:
    return (
        f"Deterministic evaluation after every epoch; {epoch_note(md)}. Seeds are paired across variants "
        f"(seed k saw the same evaluation routes); [brackets]: percentile bootstrap 95% CI over seeds; "
        f"(k of n): seeds whose own difference is > 0. AUC: a seed's mean evaluation return over the common "
        f"epochs (its area under the curve per epoch). Last window: the last {LAST} common epochs. "
        f"Lead ends: the first epoch from which IPK-MBPO is ahead at no later epoch, where ahead at an epoch "
        f"means that epoch's paired 95% CI lies above 0. Reaches a level: the first epoch from which the "
        f"mean over seeds is at or above it at every later epoch; the basic controller's (the executed "
        f"prior's) level is its mean evaluation return over the common epochs; (k of n seeds): seeds whose "
        f"own curve does so."
    )


def render_mode(md: ModeData, s: Mapping[str, Any], rec: Mapping[str, Any]) -> list[str]:
    lines = [f"## {md.label} ({md.mode})", "", *record_lines(rec), ""]
    if not md.epochs:
        return lines + ["No epoch is logged by every variant: no statistics.", ""]
    wtext = f"epochs {epoch_range(md.window)}"
    lines += [definitions(md), ""]
    lines += [
        f"**Does IPK-MBPO learn faster than the alternatives, and for how long?** {t}" for t in s["answer"].values()
    ]
    lines += [""] + side_by_side(md, s)
    lines += [
        f"### Headline ({md.label}): better = higher return / higher completion rate / more waypoints / an "
        f"earlier epoch; epochs {epoch_range(md.epochs)}, window {wtext}",
        "",
        *variant_table(md, s, list(s["headline"])),
    ]
    if s["paired"]:
        lines += [
            f"### Paired differences ({md.label}): IPK-MBPO minus X, evaluation return (positive = IPK-MBPO "
            f"better); mean over seeds of the per-seed difference",
            "",
            *paired_table(md, s["paired"].values()),
        ]
        for ipk, _ in IPK:
            comps = [c for c in s["paired"].values() if c["a"] == ipk]
            if comps:
                lines += [
                    f"### {label(ipk)} minus X at each epoch alone ({md.label}): the rows that say when a lead ends",
                    "",
                    *by_epoch_table(md, comps),
                ]
    if s["ablations"]:
        lines += [
            f"### The prior's part: IPK-MBPO against its ablations ({md.label}), evaluation return "
            f"(positive = IPK-MBPO better)",
            "",
            *paired_table(md, s["ablations"].values()),
            *by_epoch_table(md, list(s["ablations"].values())),
        ]
    for stat, text in (
        ("zeta_bas", "ζ_bas, the prior's weight in the fusion (1 = the prior alone, 0 = the actor alone)"),
        ("kl", "KL(G_bas ‖ G_gau), the prior's Gaussian against the actor's (lower = the actor nearer the prior)"),
    ):
        if s["prior_part"].get(stat):
            lines += [
                f"### The prior's part: {text}, mean over seeds per epoch ({md.label})",
                "",
                *means_table(md, s["prior_part"][stat], 3),
            ]
    if s["actor_alone"]:
        comps = list(s["actor_alone"].values())
        lines += [
            f"### The actor alone ({md.label}): IPK-MBPO's learned actor without the prior, minus X, "
            f"evaluation return by epoch (positive = actor alone better)",
            "",
            *by_epoch_table(md, comps),
            *paired_table(md, comps),
        ]
        for c in comps:
            w, ld = c["window"], c["lead"]
            if not w or not w["n"]:
                continue
            size = num(abs(w["mean"]))
            average = (
                "level with it on average"
                if size == num(0.0)
                else f"on average {'ahead of' if w['mean'] > 0 else 'behind'} it by {size}"
            )
            stays = (
                f"it is ahead from epoch {ld['ahead_from']} to the last"
                if ld["ahead_from"] is not None
                else "it is not ahead (95% CI above 0) at every epoch to the last from any epoch on"
            )
            lines.append(
                f"- Over {wtext}, the actor alone is ahead of {_the(c['b'])} in {w['ahead']} of {w['n']} "
                f"seeds; {average} (95% CI of the difference {ci_text(w, signed=True).split(' ', 1)[1]}); {stays}."
            )
        lines.append("")
    lines += diagnostics_lines(md, s.get("diagnostics"))
    if s["per_epoch"]:
        lines += [
            f"### Mean evaluation return per epoch ({md.label}), mean over seeds; better = higher; "
            f"epochs {epoch_range(md.epochs)} only",
            "",
            *means_table(md, s["per_epoch"]),
        ]
    return lines


def diagnostics_lines(md: ModeData, d: Mapping[str, Any] | None) -> list[str]:
    """The model's diagnostics and the critic's bias, early → late (`diagnostics`)."""
    if not d or not (d["model"] or d["q_bias"]):
        return []
    span = f"epochs {epoch_range(range(d['early'][0], d['early'][1] + 1))} → {epoch_range(range(d['late'][0], d['late'][1] + 1))}"
    arrow = lambda m: f"{num(m['early'], 2)} → {num(m['late'], 2)}" if m else "—"  # noqa: E731
    lines = []
    if d["model"]:
        lines += [
            f"### The model along the rollouts ({md.label}): mean over seeds, {span}. Error: the model's "
            "open-loop image-position error h steps ahead on real steps it has not trained on (lower = a "
            "better model); spread: the elites' disagreement at step h of the run's own rollouts (lower = "
            "the rollouts nearer the model's data); terminated: the share of branches a predicted "
            "out-of-view ended",
            "",
            *table(
                ["variant"] + [c.replace("model_", "").replace("rollout_", "") for c in MODEL_COLUMNS],
                [
                    [label(k)] + [arrow(row.get(c)) for c in MODEL_COLUMNS]
                    for k, row in sorted(d["model"].items(), key=lambda kv: order_key(kv[0]))
                ],
            ),
            "",
        ]
    if d["q_bias"]:
        lines += [
            f"### The critic at the evaluation's first states ({md.label}): Q − the discounted return that "
            f"followed, mean over seeds and episodes, {span} (0 = unbiased; > 0 = it over-estimates the policy)",
            "",
            *table(["series", "Q − return"], [[label(k), arrow(m)] for k, m in d["q_bias"].items()]),
            "",
        ]
    return lines


def render_tables(data: Mapping[str, ModeData], summary: Mapping[str, Any], rec: Mapping[str, Any]) -> str:
    """paper_tables.md: every mode's tables (`render_mode`)."""
    lines = [
        "# The paper's comparison: tables",
        "",
        "Generated by experiments/report.py from the per-seed logs "
        "(<mode>/<variant>/seed<k>.csv). IQM: interquartile mean of the pooled evaluation episodes of "
        "all seeds (fractional weighting at the quartiles; rliable's IQM when the count is divisible "
        "by 4).",
        "",
    ]
    for mode, md in data.items():
        lines += render_mode(md, summary[mode], rec[mode])
    return "\n".join(lines)
