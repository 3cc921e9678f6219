"""The numbers of one mode: per series its returns, IQM, completion and sample efficiency, the paired
comparisons with when each lead ends, the ablations, the prior's part, the model's diagnostics and
the critic's bias (`mode_summary`: paper_summary.json's rows)."""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .logs import ModeData
from .statistics import iqm_ci, paired_difference, quiet, rng_for, seed_mean, seed_mean_ci, settles
from .variants import (
    ABLATIONS,
    BASELINES,
    IPK,
    MODEL_COLUMNS,
    NO_TE4,
    PREFIX,
    PRIOR_AT_MBPO_SETTINGS,
    TRAINING,
    label,
    order_key,
    split,
)


def series_keys(md: ModeData) -> list[str]:
    """Every variant and, for variants with eval_actor_/eval_prior_ columns, its actor alone and
    (unless a `prior` variant holds it already: experiments/paper.py writes it from the ipk runs'
    eval_prior_ columns) its prior as executed."""
    keys = []
    for name, v in md.variants.items():
        keys.append(name)
        for part in ("actor", "prior"):
            if part == "prior" and "prior" in md.variants:
                continue
            # IPK-MBPO's own: the one program evaluates them for every variant, but SAC's and MBPO's
            # actor alone is the policy they execute, and the basic controller's an untrained network
            if name.startswith("ipk") and v.has(f"{PREFIX[part]}return"):
                keys.append(f"{name}.{part}")
    return sorted(keys, key=order_key)


def values(
    md: ModeData, key: str, stat: str, epochs: Sequence[int] | None = None, seeds: Sequence[int] | None = None
) -> np.ndarray | None:
    """(seeds, epochs) of a series' statistic ("return", "completion_rate", "waypoints"; or a full
    column name such as "eval_q0" for the variant itself)."""
    variant, prefix = split(key)
    if variant not in md.variants:
        return None
    column = stat if stat.startswith("eval_") or stat in TRAINING + MODEL_COLUMNS else prefix + stat
    return md.variants[variant].matrix(column, md.epochs if epochs is None else epochs, seeds)


def common_seeds(md: ModeData, *keys: str) -> list[int]:
    sets = [set(md.variants[split(k)[0]].seeds) for k in keys]
    return sorted(set.intersection(*sets))


def paired(md: ModeData, a: str, b: str, epochs: Sequence[int], n_boot: int, seed: int) -> dict[str, Any] | None:
    """paired_difference of the evaluation returns of series a minus b over `epochs`, on the seeds
    both have."""
    if split(a)[0] not in md.variants or split(b)[0] not in md.variants:
        return None
    seeds = common_seeds(md, a, b)
    va, vb = values(md, a, "return", epochs, seeds), values(md, b, "return", epochs, seeds)
    if va is None or vb is None or not seeds:
        return None
    got = paired_difference(va, vb, rng_for(seed, md.mode, "paired", a, b, *map(str, epochs)), n_boot)
    got["seeds"] = seeds
    return got


def lead(md: ModeData, by_epoch: Mapping[str, Any]) -> dict[str, Any]:
    """When a is ahead of b, from their paired difference at each common epoch alone: ahead where
    the epoch's 95% CI lies above 0, behind where below. "ends": the first epoch from which a is
    ahead at no later epoch (None: ahead at the last epoch, or never ahead); "ahead_from" and
    "behind_from": the first epoch from which a stays ahead (behind) to the last."""
    rows = [by_epoch.get(str(e)) or {"n": 0} for e in md.epochs]
    ahead = [bool(d["n"]) and d["low"] > 0 for d in rows]
    behind = [bool(d["n"]) and d["high"] < 0 for d in rows]
    ahead_at = [e for e, f in zip(md.epochs, ahead) if f]
    return {
        "ahead_epochs": ahead_at,
        "behind_epochs": [e for e, f in zip(md.epochs, behind) if f],
        "never_ahead": not ahead_at,
        "ends": None if not ahead_at or ahead[-1] else settles(md.epochs, [not f for f in ahead]),
        "ahead_from": settles(md.epochs, ahead),
        "behind_from": settles(md.epochs, behind),
        "n_epochs": len(md.epochs),
        "n_seeds": max((d["n"] for d in rows), default=0),
    }


def comparison(md: ModeData, a: str, b: str, n_boot: int, seed: int) -> dict[str, Any]:
    """Series a minus b: over the last window, over all common epochs (the AUC difference), at
    every epoch alone, and when a's lead ends."""
    by_epoch = {str(e): paired(md, a, b, [e], n_boot, seed) for e in md.epochs}
    return {
        "a": a,
        "b": b,
        "label": f"{label(a)} − {label(b)}",
        "window": paired(md, a, b, md.window, n_boot, seed),
        "all_epochs": paired(md, a, b, md.epochs, n_boot, seed),
        "by_epoch": by_epoch,
        "lead": lead(md, by_epoch),
    }


def prior_key(md: ModeData) -> str | None:
    """The executed prior's series: the `prior` variant, else the ipk runs' eval_prior_ columns."""
    if "prior" in md.variants:
        return "prior"
    return "ipk.prior" if "ipk" in md.variants and md.variants["ipk"].has("eval_prior_return") else None


def reach(md: ModeData, key: str, level: float) -> dict[str, Any] | None:
    """When series `key` reaches `level` and stays there: the first epoch from which its mean over
    seeds is >= level at every later common epoch (None: below it at the last), and per seed the
    same on the seed's own curve."""
    vals = values(md, key, "return")
    if vals is None or not math.isfinite(level):
        return None
    seeds = sorted(md.variants[split(key)[0]].seeds)
    kept = np.isfinite(vals).any(axis=1)
    vals, seeds = vals[kept], [k for k, keep in zip(seeds, kept) if keep]
    if not len(seeds):
        return None
    with np.errstate(all="ignore"), quiet():
        mean = np.nanmean(vals, axis=0)
    per_seed = {str(k): settles(md.epochs, row >= level) for k, row in zip(seeds, vals)}
    return {
        "level": level,
        "epoch": settles(md.epochs, mean >= level),
        "per_seed": per_seed,
        "reached": sum(e is not None for e in per_seed.values()),
        "n": len(seeds),
    }


def _level_key(md: ModeData, name: str) -> str | None:
    return prior_key(md) if name == "prior" else name if name in md.variants else None


def levels(md: ModeData) -> dict[str, float]:
    """The sample-efficiency levels: the basic controller's and the executed prior's mean
    evaluation return over the common epochs (mean over seeds of each seed's mean)."""
    keys = {name: _level_key(md, name) for name in ("basic", "prior")}
    return {name: seed_mean(values(md, key, "return")) for name, key in keys.items() if key is not None}


def headline_rows(md: ModeData, n_boot: int, seed: int) -> dict[str, Any]:
    rows = {}
    win = md.window
    targets = levels(md)
    for key in series_keys(md):
        variant, prefix = split(key)
        v = md.variants[variant]
        ret_all = values(md, key, "return")
        ret_win = values(md, key, "return", win)
        pooled = v.pooled(prefix + "episode_returns", win)
        rows[key] = {
            "label": label(key),
            "n_seeds": len(v.seeds),
            "epochs": [md.epochs[0], md.epochs[-1]] if md.epochs else None,
            "return_all": None
            if ret_all is None
            else seed_mean_ci(ret_all, rng_for(seed, md.mode, "all", key), n_boot),
            "return_window": None
            if ret_win is None
            else seed_mean_ci(ret_win, rng_for(seed, md.mode, "win", key), n_boot),
            "iqm_window": None if pooled is None else iqm_ci(pooled, rng_for(seed, md.mode, "iqm", key), n_boot),
            "completion_rate_all": seed_mean(values(md, key, "completion_rate")),
            "completion_rate_window": seed_mean(values(md, key, "completion_rate", win)),
            "waypoints_window": seed_mean(values(md, key, "waypoints", win)),
            # a level's own series is not measured against it
            "reach": {name: reach(md, key, level) for name, level in targets.items() if key != _level_key(md, name)},
        }
    return rows


def comparisons(md: ModeData) -> list[tuple[str, str, str]]:
    """(a, b, baseline) for "a minus b": IPK-MBPO against each baseline at H̄=−2, and the −4
    variant against the −4 baselines (and the ones without a target entropy)."""
    out = []
    for ipk, suffix in IPK:
        if ipk not in md.variants:
            continue
        for base in BASELINES:
            other = prior_key(md) if base == "prior" else base if base in NO_TE4 else base + suffix
            if other is not None and split(other)[0] in md.variants:
                out.append((ipk, other, base))
    return out


def actor_comparisons(md: ModeData) -> list[tuple[str, str]]:
    if "ipk" not in md.variants or not md.variants["ipk"].has("eval_actor_return"):
        return []
    out = [("ipk.actor", b) for b in (prior_key(md), "sac_matched", "sac") if b and split(b)[0] in md.variants]
    if "ipk_actor_rollouts" in md.variants:  # the actor trained on its own rollouts (issue: why it stays below)
        out += [("ipk_actor_rollouts.actor", b) for b in ("ipk.actor", prior_key(md)) if b]
    return out


def per_epoch_means(md: ModeData, keys: Iterable[str], stat: str) -> dict[str, Any]:
    """Per series the mean over seeds of `stat` at each common epoch, and over all of them."""
    got = {}
    for key in keys:
        vals = values(md, key, stat)
        if vals is None or not np.isfinite(vals).any():
            continue
        with np.errstate(all="ignore"), quiet():
            col = np.nanmean(vals, axis=0)
        got[key] = {
            "label": label(key),
            "by_epoch": {str(e): float(m) for e, m in zip(md.epochs, col)},
            "mean": seed_mean(vals),
        }
    return got


def thirds(epochs: Sequence[int]) -> tuple[list[int], list[int]]:
    """The first and the last third of the common epochs (early and late)."""
    n = max(1, len(epochs) // 3)
    return list(epochs[:n]), list(epochs[-n:])


def diagnostics(md: ModeData) -> dict[str, Any]:
    """Early and late means over seeds and epochs (`thirds`): of the model's diagnostics
    (`MODEL_COLUMNS`) for the variants that log them, and of the critic's bias at each evaluation
    episode's first state, Q − the discounted return that followed (eval_q0 − eval_mc_return0),
    for every series with a critic (the actor alone too)."""
    early, late = thirds(md.epochs)

    def means(matrix_of) -> dict[str, float] | None:
        got = {}
        for name, epochs in (("early", early), ("late", late)):
            m = matrix_of(epochs)
            got[name] = seed_mean(m)
        return got if any(np.isfinite(v) for v in got.values()) else None

    model = {}
    for name, v in md.variants.items():
        row = {c: means(lambda es, c=c: v.matrix(c, es)) for c in MODEL_COLUMNS if v.has(c)}
        if any(row.values()):
            model[name] = row
    bias = {}
    for key in series_keys(md):
        variant, prefix = split(key)
        v = md.variants[variant]
        if not (v.has(prefix + "q0") and v.has(prefix + "mc_return0")):
            continue
        got = means(lambda es: v.matrix(prefix + "q0", es) - v.matrix(prefix + "mc_return0", es))
        if got is not None:
            bias[key] = got
    return {"early": [early[0], early[-1]], "late": [late[0], late[-1]], "model": model, "q_bias": bias}


def mode_summary(md: ModeData, n_boot: int, seed: int) -> dict[str, Any]:
    win = md.window
    summary: dict[str, Any] = {
        "label": md.label,
        "common_epochs": [md.epochs[0], md.epochs[-1]] if md.epochs else None,
        "n_common_epochs": len(md.epochs),
        "window": [win[0], win[-1]] if win else None,
        "beyond_common_range": md.beyond,
        "variants": {k: {"label": label(k), "seeds": sorted(md.variants[split(k)[0]].seeds)} for k in series_keys(md)},
    }
    if not md.epochs:
        return summary
    summary["levels"] = levels(md)
    summary["headline"] = headline_rows(md, n_boot, seed)
    summary["paired"] = {
        f"{a} - {b}": {**comparison(md, a, b, n_boot, seed), "baseline": base} for a, b, base in comparisons(md)
    }
    pairs = [("ipk", b) for b in ABLATIONS] + list(PRIOR_AT_MBPO_SETTINGS)
    summary["ablations"] = {
        f"{a} - {b}": comparison(md, a, b, n_boot, seed) for a, b in pairs if a in md.variants and b in md.variants
    }
    summary["actor_alone"] = {f"{a} - {b}": comparison(md, a, b, n_boot, seed) for a, b in actor_comparisons(md)}
    ipks = [k for k in series_keys(md) if k.partition(".")[0].startswith("ipk") and "." not in k]
    summary["prior_part"] = {stat: per_epoch_means(md, ipks, stat) for stat in ("zeta_bas", "kl")}
    summary["per_epoch"] = per_epoch_means(md, series_keys(md), "return")
    summary["diagnostics"] = diagnostics(md)
    return summary
