"""The paper's comparison as tables and figures, from the per-seed CSV logs of experiments/paper.py.

  python experiments/report.py --out experiments/results/paper [--n-boot 10000] [--seed 0] [--no-figures]

Reads <out>/<mode>/<variant>/seed<k>.csv (mode: tracking = Mode I, distance = Mode II; one row per
epoch; PILCO's from experiments/pilco_runs.py as the variant `pilco`) and writes into <out>:

  headline.md         per mode: IPK-MBPO minus each baseline (H̄=−2 and H̄=−4 side by side), each
                      variant's return, IQM, completion rate and sample efficiency, and the sentence
                      that answers "does IPK-MBPO learn faster than the alternatives, and for how long?"
  paper_tables.md     per mode: what the record holds and lacks, the headline tables, paired
                      differences with when each lead ends, the ablations, the prior's part (ζ_bas
                      and KL by epoch, the actor alone against the prior and SAC matched by epoch),
                      mean return per epoch
  paper_summary.json  the same numbers, machine-readable: mode -> table -> rows
  figures.md          a caption per figure (what the band is, n)
  <mode>_<question>.png (200 dpi) and .pdf: return_vs_baselines, return_te4, lead, completion_rate,
                      waypoints, actor_alone, ablations, zeta_bas, kl, q_vs_mc, paired_diff

Statistics (pure numpy; every random draw from an explicit np.random.default_rng):

* Only the epochs that every seed of every variant of a mode logged (the common epoch range) enter
  any statistic of that mode; the "last window" is its last 5 epochs (all of them when fewer).
* Seeds are paired across variants (seed k of every variant saw the same evaluation routes at every
  epoch), so a difference between two variants is taken per seed: d_s = mean over the window's
  epochs of a minus that of b; reported are mean_s d_s, its percentile bootstrap 95% CI (seeds
  resampled with replacement) and how many seeds have d_s > 0. Over all common epochs this is the
  paired difference of the areas under the curves: a seed's AUC is taken as its mean evaluation
  return over the common epochs (the area under its per-epoch curve, one unit per epoch, divided by
  the number of epochs), so "AUC" and "mean over all epochs" are one number.
* IPK-MBPO is *ahead* of X at an epoch when that epoch's paired 95% CI lies above 0; its lead
  *ends* at the first epoch from which it is ahead at no later epoch (none when it is ahead at the
  last epoch; "never ahead" when it is ahead at none); X is ahead *from* epoch F when the CI lies
  below 0 at F and every later epoch.
* Sample efficiency: a level L is the basic controller's (or the executed prior's) mean evaluation
  return over all common epochs (mean over seeds of each seed's mean); a variant *reaches* L at the
  first epoch from which its mean over seeds is >= L at every later epoch ("never" when below L at
  the last epoch); per seed likewise on the seed's own curve.
* IQM (interquartile mean, as in rliable) of the pooled evaluation episodes of all seeds over the
  window, with fractional weighting (see `iqm`), and a bootstrap 95% CI over seeds (a resample of
  seeds pools its seeds' episodes).
* Curves: the mean over seeds per epoch with a percentile bootstrap 95% band (seeds resampled).

An incomplete record (seeds, epochs or variants missing, a CSV that cannot be read) is reported as
far as it goes; what is missing is listed at the top of each mode's tables and in headline.md.

The script does not import jax or ipk_jax: numpy and matplotlib only.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import pathlib
import re
import sys
import zlib
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

N_BOOT = 10_000
LEVEL = 0.95
MODES = {"tracking": "Mode I", "distance": "Mode II"}
DEFAULT_OUT = pathlib.Path(__file__).resolve().parent / "results" / "paper"

# Variant (directory) order in tables; unknown variants follow, sorted. "<variant>.actor" is an IPK
# variant's learned actor alone (its eval_actor_* columns), "<variant>.prior" its prior as executed
# inside that run (eval_prior_*).
ORDER = (
    "basic",
    "prior",
    "sac",
    "sac_te4",
    "sac_matched",
    "sac_matched_te4",
    "mbpo",
    "mbpo_te4",
    "mbpo_matched",
    "mbpo_matched_te4",
    "pilco",
    "ipk",
    "ipk.actor",
    "ipk.prior",
    "ipk_te4",
    "ipk_te4.actor",
    "ipk_te4.prior",
    "ipk_stored",
    "ipk_stored.actor",
    "ipk_zeta1",
    "ipk_zeta1.actor",
    "ipk_mbpo_rollouts",
    "ipk_mbpo_rollouts.actor",
    "ipk_actor_rollouts",
    "ipk_actor_rollouts.actor",
)
LABELS = {
    "basic": "basic controller",
    "prior": "prior as executed",
    "sac": "SAC (H̄=−2)",
    "sac_te4": "SAC (H̄=−4)",
    "sac_matched": "SAC matched (H̄=−2)",
    "sac_matched_te4": "SAC matched (H̄=−4)",
    "mbpo": "MBPO (H̄=−2)",
    "mbpo_te4": "MBPO (H̄=−4)",
    "mbpo_matched": "MBPO matched (H̄=−2)",
    "mbpo_matched_te4": "MBPO matched (H̄=−4)",
    "pilco": "PILCO",
    "ipk": "IPK-MBPO",
    "ipk.actor": "IPK-MBPO actor alone",
    "ipk.prior": "prior inside the IPK-MBPO run",
    "ipk_te4": "IPK-MBPO (H̄=−4)",
    "ipk_te4.actor": "IPK-MBPO (H̄=−4) actor alone",
    "ipk_stored": "IPK-MBPO (stored KL)",
    "ipk_zeta1": "IPK-MBPO (ζ_bas = 1)",
    "ipk_mbpo_rollouts": "IPK-MBPO (MBPO's rollouts)",
    "ipk_mbpo_rollouts.actor": "IPK-MBPO (MBPO's rollouts) actor alone",
    "ipk_actor_rollouts": "IPK-MBPO (the actor's rollouts)",
    "ipk_actor_rollouts.actor": "IPK-MBPO (the actor's rollouts) actor alone",
}
# Colours by algorithm family (IPK-MBPO red, SAC blue, MBPO green, basic grey, prior brown); a
# "matched" baseline is a lighter shade of its family, a _te4 variant the same colour dashed, the
# actor alone its fused variant's colour dotted.
COLOURS = {
    "ipk": "#d62728",
    "ipk_stored": "#ff7f0e",
    "ipk_zeta1": "#e377c2",
    "ipk_mbpo_rollouts": "#8c564b",
    "ipk_actor_rollouts": "#bcbd22",
    "sac": "#1f4e99",
    "sac_matched": "#5aa5e0",
    "mbpo": "#1b7a1b",
    "mbpo_matched": "#7cc46a",
    "basic": "#555555",
    "prior": "#8c564b",
    "pilco": "#9467bd",
}
SPARE = ("#17becf", "#7f7f7f", "#aec7e8")
MAIN = ("ipk", "sac", "sac_matched", "mbpo", "mbpo_matched", "pilco", "basic", "prior")
TE4 = ("ipk_te4", "sac_te4", "sac_matched_te4", "mbpo_te4", "mbpo_matched_te4", "pilco", "basic", "prior")
BASELINES = ("basic", "prior", "sac", "sac_matched", "mbpo", "mbpo_matched", "pilco")
LEARNERS = ("sac", "sac_matched", "mbpo", "mbpo_matched", "pilco")  # the alternatives that learn
NON_LEARNERS = ("basic", "prior")
NO_TE4 = ("basic", "prior", "pilco")  # no target entropy: compared with IPK-MBPO at both
ABLATIONS = ("ipk_zeta1", "ipk_stored", "ipk_mbpo_rollouts", "ipk_actor_rollouts")
# (a, b) pairs beside "ipk - ablation": the prior's part at MBPO's rollout settings
PRIOR_AT_MBPO_SETTINGS = (("ipk_mbpo_rollouts", "mbpo"),)
IPK = (("ipk", ""), ("ipk_te4", "_te4"))  # IPK-MBPO at H̄=−2 and −4, the suffix of its baselines
# What experiments/paper.py runs (its VARIANTS and the derived prior); pilco comes from
# experiments/pilco_runs.py and is missing only where its setup-pilco.json says it ran.
# Variants beside the comparison: experiments/paper.py runs them only when --variants names them,
# so a record without them is complete.
BESIDE = ("ipk_actor_rollouts",)
EXPECTED = tuple(k for k in ORDER if "." not in k and k != "pilco" and k not in BESIDE)
LAST = 5  # the last window: the last 5 common epochs
PREFIX = {"": "eval_", "actor": "eval_actor_", "prior": "eval_prior_"}
RETURN_AXIS = "evaluation return (higher is better)"
TRAINING = ("kl", "zeta_bas", "mbpo_share")  # training-time columns, logged as they are named
# the model's diagnostics (docs/method.md §6.3), logged at each epoch's last model training
MODEL_COLUMNS = (
    "model_error_h1",
    "model_error_h5",
    "model_error_h20",
    "rollout_spread_h1",
    "rollout_spread_h5",
    "rollout_spread_h20",
    "rollout_terminated",
)


class NoRuns(FileNotFoundError):
    """--out holds no <mode>/<variant>/seed<k>.csv."""


# ------------------------------------------------------------------------------ statistics
def _rng(seed: int, *keys: str) -> np.random.Generator:
    """A generator for one statistic: seeded by `seed` and the statistic's name, so every number is
    reproducible and independent of the order the report computes them in."""
    return np.random.default_rng([seed, *(zlib.crc32(k.encode()) for k in keys)])


def _percentiles(boot: np.ndarray, level: float = LEVEL, axis: int = 0) -> tuple[Any, Any]:
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(boot, [tail, 100 - tail], axis=axis)
    return low, high


def paired_difference(
    a: np.ndarray,
    b: np.ndarray,
    rng: np.random.Generator,
    n_boot: int = N_BOOT,
    epochs: slice | Sequence[int] | np.ndarray | None = None,
    level: float = LEVEL,
) -> dict[str, Any]:
    """Paired difference of two variants. `a`, `b`: (seeds, epochs) per-seed per-epoch evaluation
    returns, row s of both the same seed; `epochs` (a slice or column indices) restricts both to an
    epoch window. Per seed d_s = mean_e a[s, e] − mean_e b[s, e] (NaN epochs skipped; a seed with
    no finite value on either side is left out). Returns {"mean": mean_s d_s, "low", "high": the
    percentile bootstrap CI (seeds resampled with replacement, `n_boot` times, from `rng`),
    "ahead": the number of seeds with d_s > 0, "n": seeds used, "per_seed": [d_s]}."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(f"a and b must be (seeds, epochs) of one shape, got {a.shape} and {b.shape}")
    if epochs is not None:
        a, b = a[:, epochs], b[:, epochs]
    with np.errstate(all="ignore"), _quiet():
        d = np.nanmean(a, axis=1) - np.nanmean(b, axis=1)
    d = d[np.isfinite(d)]
    n = len(d)
    if n == 0:
        return {"mean": math.nan, "low": math.nan, "high": math.nan, "ahead": 0, "n": 0, "per_seed": []}
    boot = d[rng.integers(0, n, size=(n_boot, n))].mean(axis=1)
    low, high = _percentiles(boot, level)
    return {
        "mean": float(d.mean()),
        "low": float(low),
        "high": float(high),
        "ahead": int((d > 0).sum()),
        "n": n,
        "per_seed": [float(v) for v in d],
    }


def _iqm_weights(n: int) -> np.ndarray:
    """Weights of the sorted values for `iqm`: value i covers the quantile interval [i/n, (i+1)/n];
    its weight is that interval's overlap with [1/4, 3/4], normalised to sum to 1."""
    edges = np.arange(n + 1, dtype=float)
    w = np.clip(np.minimum(edges[1:], 0.75 * n) - np.maximum(edges[:-1], 0.25 * n), 0.0, None)
    return w / w.sum()


def iqm(x: Iterable[float]) -> float:
    """Interquartile mean of the finite values of `x`: the mean of the empirical quantile function
    over [0.25, 0.75], i.e. sort, drop the lowest and highest 25% by count, and where 25% is not a
    whole number of values weight the two boundary values fractionally. Example: for
    [0, 1, 2, 10, 100], 1.25 values are dropped at either end, so the IQM is
    (0.75·1 + 2 + 0.75·10) / 2.5 = 4.1. When the count is divisible by 4 this is exactly rliable's
    IQM (scipy.stats.trim_mean(x, 0.25), which otherwise rounds the dropped count down)."""
    x = np.sort(np.asarray(list(x) if not isinstance(x, np.ndarray) else x, float).ravel())
    x = x[np.isfinite(x)]
    if not len(x):
        return math.nan
    return float(_iqm_weights(len(x)) @ x)


def iqm_ci(
    per_seed: Sequence[np.ndarray], rng: np.random.Generator, n_boot: int = N_BOOT, level: float = LEVEL
) -> dict[str, Any]:
    """IQM of the pooled episodes of all seeds (`per_seed[s]`: seed s's episode returns over the
    chosen epochs) with a percentile bootstrap CI over seeds: a resample draws seeds with
    replacement and takes the IQM of their pooled episodes. Returns {"iqm", "low", "high", "n"
    (seeds), "episodes"}."""
    seeds = [np.asarray(v, float)[np.isfinite(np.asarray(v, float))] for v in per_seed]
    seeds = [v for v in seeds if len(v)]
    n = len(seeds)
    if n == 0:
        return {"iqm": math.nan, "low": math.nan, "high": math.nan, "n": 0, "episodes": 0}
    value = iqm(np.concatenate(seeds))
    picks = rng.integers(0, n, size=(n_boot, n))
    sizes = {len(v) for v in seeds}
    if len(sizes) == 1:  # the usual case: vectorised
        pooled = np.sort(np.stack(seeds)[picks].reshape(n_boot, -1), axis=1)
        boot = pooled @ _iqm_weights(pooled.shape[1])
    else:
        boot = np.array([iqm(np.concatenate([seeds[i] for i in row])) for row in picks])
    low, high = _percentiles(boot, level)
    return {"iqm": value, "low": float(low), "high": float(high), "n": n, "episodes": int(sum(len(v) for v in seeds))}


def mean_band(
    values: np.ndarray, rng: np.random.Generator, n_boot: int = N_BOOT, level: float = LEVEL
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, low, high) per column of `values` (seeds, epochs): the mean over seeds and its
    percentile bootstrap band (seeds resampled with replacement; each resample's mean per epoch).
    NaNs are skipped; with one seed the band is the line itself."""
    values = np.asarray(values, float)
    if values.ndim != 2 or values.shape[0] < 1:
        raise ValueError(f"values must be (seeds, epochs) with at least one seed, got {values.shape}")
    with np.errstate(all="ignore"), _quiet():
        mean = np.nanmean(values, axis=0)
        picks = rng.integers(0, values.shape[0], size=(n_boot, values.shape[0]))
        boot = np.nanmean(values[picks], axis=1)
        low, high = _percentiles(boot, level)
    return mean, low, high


def seed_mean_ci(
    values: np.ndarray, rng: np.random.Generator, n_boot: int = N_BOOT, level: float = LEVEL
) -> dict[str, Any]:
    """Mean over seeds of each seed's mean over the epochs (columns) of `values` (seeds, epochs),
    with a percentile bootstrap CI over seeds. Returns {"mean", "low", "high", "n"}."""
    with np.errstate(all="ignore"), _quiet():
        per_seed = np.nanmean(np.asarray(values, float), axis=1)
    per_seed = per_seed[np.isfinite(per_seed)]
    n = len(per_seed)
    if n == 0:
        return {"mean": math.nan, "low": math.nan, "high": math.nan, "n": 0}
    boot = per_seed[rng.integers(0, n, size=(n_boot, n))].mean(axis=1)
    low, high = _percentiles(boot, level)
    return {"mean": float(per_seed.mean()), "low": float(low), "high": float(high), "n": n}


class _quiet:
    """Silence numpy's "Mean of empty slice" warnings (an all-NaN column is a NaN, on purpose)."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        return self._w.__exit__(*exc)


# ------------------------------------------------------------------------------------ data
def _is_text(column: str) -> bool:
    return column.endswith("episode_returns")


def _float(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "") else math.nan
    except ValueError:
        return math.nan


def _episodes(text: str | None) -> np.ndarray:
    """The returns of one epoch's evaluation episodes ("12.5 -3.0 40.1 7.7"; commas and ';' too)."""
    if not text:
        return np.zeros(0)
    return np.array(
        [v for v in (_float(t) for t in re.split(r"[\s,;]+", text.strip().strip("[]")) if t) if math.isfinite(v)]
    )


@dataclass
class Seed:
    """One seed's log: its epochs (ints) and per column a value per epoch (the last row of an epoch
    logged twice, as after a resumed run)."""

    epochs: list[int]
    columns: dict[str, dict[int, Any]]


def read_seed(path: pathlib.Path) -> Seed:
    """One seed's CSV; a file that cannot be read or parsed is a seed with no epochs (reported
    missing by `record`), never an error."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error):
        return Seed([], {})
    columns: dict[str, dict[int, Any]] = {}
    epochs: list[int] = []
    for row in rows:
        epoch = _float(row.get("epoch"))
        if not math.isfinite(epoch):
            continue
        epoch = int(round(epoch))
        if epoch not in epochs:
            epochs.append(epoch)
        for name, text in row.items():
            if name is None or name == "epoch":
                continue
            columns.setdefault(name, {})[epoch] = _episodes(text) if _is_text(name) else _float(text)
    return Seed(sorted(epochs), columns)


@dataclass
class Variant:
    name: str
    seeds: dict[int, Seed]

    def has(self, column: str) -> bool:
        return any(column in s.columns for s in self.seeds.values())

    def matrix(self, column: str, epochs: Sequence[int], seeds: Sequence[int] | None = None) -> np.ndarray | None:
        """(seeds, epochs) values of a numeric column (NaN where missing), None if no seed logged it."""
        if not self.has(column):
            return None
        seeds = sorted(self.seeds) if seeds is None else seeds
        return np.array([[_scalar(self.seeds[k].columns.get(column, {}).get(e)) for e in epochs] for k in seeds])

    def pooled(self, column: str, epochs: Sequence[int], seeds: Sequence[int] | None = None) -> list[np.ndarray] | None:
        """Per seed, its episode returns (a text column) pooled over `epochs`; None if none logged it."""
        if not self.has(column):
            return None
        seeds = sorted(self.seeds) if seeds is None else seeds
        got = []
        for k in seeds:
            col = self.seeds[k].columns.get(column, {})
            got.append(np.concatenate([np.zeros(0)] + [col[e] for e in epochs if e in col]))
        return got if any(len(v) for v in got) else None


def _scalar(v: Any) -> float:
    return math.nan if v is None or isinstance(v, np.ndarray) else float(v)


@dataclass
class ModeData:
    mode: str
    label: str
    variants: dict[str, Variant]
    epochs: list[int]  # the common epochs: logged by every seed of every variant
    beyond: dict[str, int] = field(default_factory=dict)  # variant -> its last epoch, where past the common range

    @property
    def window(self) -> list[int]:
        """The last LAST common epochs (all of them when fewer)."""
        return self.epochs[-LAST:]


def _seed_id(path: pathlib.Path) -> int | None:
    m = re.fullmatch(r"seed(\d+)\.csv", path.name)
    return int(m.group(1)) if m else None


def load(out: pathlib.Path) -> dict[str, ModeData]:
    """Every <out>/<mode>/<variant>/seed<k>.csv, by mode (tracking before distance)."""
    out = pathlib.Path(out)
    data = {}
    for mode, label in MODES.items():
        variants = {}
        for folder in sorted(p for p in (out / mode).glob("*") if p.is_dir()) if (out / mode).is_dir() else []:
            seeds = {k: read_seed(p) for p in folder.glob("seed*.csv") if (k := _seed_id(p)) is not None}
            seeds = {k: s for k, s in sorted(seeds.items()) if s.epochs}
            if seeds:
                variants[folder.name] = Variant(folder.name, seeds)
        if not variants:
            continue
        sets = [set(s.epochs) for v in variants.values() for s in v.seeds.values()]
        common = sorted(set.intersection(*sets))
        last = max(common) if common else -1
        beyond = {name: max(e for s in v.seeds.values() for e in s.epochs) for name, v in variants.items()}
        beyond = {name: e for name, e in beyond.items() if e > last}
        variants = dict(sorted(variants.items(), key=lambda kv: _order(kv[0])))
        data[mode] = ModeData(mode, label, variants, common, beyond)
    if not data:
        raise NoRuns(f"no <mode>/<variant>/seed<k>.csv under {out} (modes: {', '.join(MODES)})")
    return data


def _json(path: pathlib.Path) -> dict:
    """A JSON object from `path`; {} when it is missing or unreadable."""
    try:
        got = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return got if isinstance(got, dict) else {}


def record(out: pathlib.Path, data: Mapping[str, ModeData]) -> dict[str, Any]:
    """What the record in `out` holds and lacks, per mode: the variants experiments/paper.py runs
    (and any other with a folder or a setup-<variant>.json) without a readable seed, the seeds a
    variant lacks (those its setup-<variant>.json names, else those any variant of the mode logged),
    the seeds short of the run's epochs (timing.json's "epochs", else the most any seed logged) and
    the seed<k>.csv that hold no readable epoch."""
    out = pathlib.Path(out)
    target = _json(out / "timing.json").get("epochs")
    modes: dict[str, Any] = {}
    for mode in MODES:
        folder = out / mode
        md = data.get(mode)
        present = md.variants if md else {}
        setups = {
            p.name[len("setup-") : -len(".json")]: _json(p).get("seeds") for p in sorted(folder.glob("setup-*.json"))
        }
        folders = [p.name for p in sorted(folder.glob("*")) if p.is_dir() and any(p.glob("seed*.csv"))]
        names = list(dict.fromkeys([*EXPECTED, *setups, *folders, *present]))
        logged = sorted({e for v in present.values() for s in v.seeds.values() for e in s.epochs})
        last = target if isinstance(target, int) and target > 0 else (logged[-1] if logged else 0)
        all_seeds = sorted({k for v in present.values() for k in v.seeds})
        gaps: dict[str, Any] = {"missing_variants": [], "missing_seeds": {}, "short": {}, "unreadable": []}
        for name in names:
            v = present.get(name)
            have = set(v.seeds) if v else set()
            files = {k for p in (folder / name).glob("seed*.csv") if (k := _seed_id(p)) is not None}
            gaps["unreadable"] += [f"{mode}/{name}/seed{k}.csv" for k in sorted(files - have)]
            if not have:
                gaps["missing_variants"].append(name)
                continue
            want = setups.get(name) if isinstance(setups.get(name), list) else all_seeds
            if lacking := sorted(set(want) - have):
                gaps["missing_seeds"][name] = lacking
            short = {
                str(k): {"last": s.epochs[-1], "missing": len(set(range(1, last + 1)) - set(s.epochs))}
                for k, s in v.seeds.items()
                if set(range(1, last + 1)) - set(s.epochs)
            }
            if short:
                gaps["short"][name] = short
        modes[mode] = {
            **gaps,
            "epochs": last,
            "seeds": all_seeds,
            "present": list(present),
            "complete": not any(gaps.values()),
        }
    return modes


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


def _order(key: str) -> tuple[int, str]:
    return (ORDER.index(key), "") if key in ORDER else (len(ORDER), key)


# -------------------------------------------------------------------------------- series
def split(key: str) -> tuple[str, str]:
    """ "ipk.actor" -> ("ipk", "eval_actor_"); "sac" -> ("sac", "eval_")."""
    variant, _, part = key.partition(".")
    return variant, PREFIX[part]


def label(key: str) -> str:
    if key in LABELS:
        return LABELS[key]
    variant, _, part = key.partition(".")
    base = LABELS.get(variant, variant)
    return {"": base, "actor": f"{base} actor alone", "prior": f"prior inside the {base} run"}[part]


def family(key: str) -> str:
    variant = key.partition(".")[0]
    return variant[: -len("_te4")] if variant.endswith("_te4") else variant


def colour(key: str) -> str:
    fam = family(key)
    if fam in COLOURS:
        return COLOURS[fam]
    for prefix in ("ipk", "sac_matched", "mbpo_matched", "sac", "mbpo"):
        if fam.startswith(prefix):
            return COLOURS[prefix]
    return SPARE[zlib.crc32(fam.encode()) % len(SPARE)]


def linestyle(key: str) -> str:
    variant, _, part = key.partition(".")
    if part:
        return ":"
    if variant in NON_LEARNERS or variant.endswith("_te4"):
        return "--"
    return "-"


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
    return sorted(keys, key=_order)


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
    got = paired_difference(va, vb, _rng(seed, md.mode, "paired", a, b, *map(str, epochs)), n_boot)
    got["seeds"] = seeds
    return got


def settles(epochs: Sequence[int], flags: Iterable[bool]) -> int | None:
    """The first of `epochs` from which `flags` holds there and at every later epoch; None when it
    fails at the last one (or there is none)."""
    start = None
    for e, flag in zip(epochs, flags):
        start = (e if start is None else start) if flag else None
    return start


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
    with np.errstate(all="ignore"), _quiet():
        mean = np.nanmean(vals, axis=0)
    per_seed = {str(k): settles(md.epochs, row >= level) for k, row in zip(seeds, vals)}
    return {
        "level": level,
        "epoch": settles(md.epochs, mean >= level),
        "per_seed": per_seed,
        "reached": sum(e is not None for e in per_seed.values()),
        "n": len(seeds),
    }


# --------------------------------------------------------------------------------- tables
def _range(epochs: Sequence[int]) -> str:
    if not epochs:
        return "none"
    lo, hi = epochs[0], epochs[-1]
    text = f"{lo}–{hi}" if hi != lo else f"{lo}"
    return text if len(epochs) == hi - lo + 1 else f"{text} ({len(epochs)} epochs)"


def _num(v: Any, digits: int = 1, signed: bool = False) -> str:
    if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
        return "–"
    if float(f"{v:.{digits}f}") == 0.0:
        v = 0.0  # no "−0.0"
    text = f"{v:+.{digits}f}" if signed and v else f"{v:.{digits}f}"
    return text.replace("-", "−")


def _ci(d: Mapping[str, Any] | None, key: str = "mean", digits: int = 1, signed: bool = False) -> str:
    if not d or not math.isfinite(d.get(key, math.nan)):
        return "–"
    return f"{_num(d[key], digits, signed)} [{_num(d['low'], digits, signed)}, {_num(d['high'], digits, signed)}]"


def _ahead(d: Mapping[str, Any] | None) -> str:
    return f"{d['ahead']} of {d['n']}" if d and d["n"] else "–"


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
        *("| " + " | ".join(r) + " |" for r in rows),
    ]


def _epoch_note(md: ModeData) -> str:
    note = f"common epochs {_range(md.epochs)} (the epochs every seed of every variant logged)"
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


def _nanmean(x: np.ndarray | None) -> float:
    if x is None:
        return math.nan
    with np.errstate(all="ignore"), _quiet():
        per_seed = np.nanmean(x, axis=1)
    per_seed = per_seed[np.isfinite(per_seed)]
    return float(per_seed.mean()) if len(per_seed) else math.nan


def _level_key(md: ModeData, name: str) -> str | None:
    return prior_key(md) if name == "prior" else name if name in md.variants else None


def levels(md: ModeData) -> dict[str, float]:
    """The sample-efficiency levels: the basic controller's and the executed prior's mean
    evaluation return over the common epochs (mean over seeds of each seed's mean)."""
    keys = {name: _level_key(md, name) for name in ("basic", "prior")}
    return {name: _nanmean(values(md, key, "return")) for name, key in keys.items() if key is not None}


def headline(md: ModeData, n_boot: int, seed: int) -> dict[str, Any]:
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
            "return_all": None if ret_all is None else seed_mean_ci(ret_all, _rng(seed, md.mode, "all", key), n_boot),
            "return_window": None
            if ret_win is None
            else seed_mean_ci(ret_win, _rng(seed, md.mode, "win", key), n_boot),
            "iqm_window": None if pooled is None else iqm_ci(pooled, _rng(seed, md.mode, "iqm", key), n_boot),
            "completion_rate_all": _nanmean(values(md, key, "completion_rate")),
            "completion_rate_window": _nanmean(values(md, key, "completion_rate", win)),
            "waypoints_window": _nanmean(values(md, key, "waypoints", win)),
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


def _every(epochs: Sequence[int]) -> list[int]:
    """Every epoch, or every 5th (and the first and last) when there are more than 30."""
    if len(epochs) <= 30:
        return list(epochs)
    return [e for i, e in enumerate(epochs) if i == 0 or e % 5 == 0 or i == len(epochs) - 1]


def per_epoch_means(md: ModeData, keys: Iterable[str], stat: str) -> dict[str, Any]:
    """Per series the mean over seeds of `stat` at each common epoch, and over all of them."""
    got = {}
    for key in keys:
        vals = values(md, key, stat)
        if vals is None or not np.isfinite(vals).any():
            continue
        with np.errstate(all="ignore"), _quiet():
            col = np.nanmean(vals, axis=0)
        got[key] = {
            "label": label(key),
            "by_epoch": {str(e): float(m) for e, m in zip(md.epochs, col)},
            "mean": _nanmean(vals),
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
            got[name] = _nanmean(m)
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
    summary["headline"] = headline(md, n_boot, seed)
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
    summary["answer"] = {ipk: answer(md, summary, ipk) for ipk, _ in IPK if ipk in md.variants}
    return summary


# ------------------------------------------------------------------------------- rendering
def _cell(d: Mapping[str, Any] | None) -> str:
    """A paired difference: mean [95% CI] (seeds ahead)."""
    return "–" if not d or not d["n"] else f"{_ci(d, signed=True)} ({_ahead(d)})"


def _lead_text(lead_: Mapping[str, Any], other: str = "X") -> str:
    """When IPK-MBPO's lead ends, in words (see `lead`)."""
    behind = f"; {other} ahead from epoch {lead_['behind_from']}" if lead_["behind_from"] is not None else ""
    if lead_["never_ahead"]:
        return "never ahead" + behind
    ahead = f"ahead at {len(lead_['ahead_epochs'])} of {lead_['n_epochs']} epochs"
    if lead_["ends"] is None:
        return f"ahead at the last epoch ({ahead})"
    return f"ends at epoch {lead_['ends']} ({ahead}, last at epoch {lead_['ahead_epochs'][-1]}){behind}"


def _reach_text(r: Mapping[str, Any] | None) -> str:
    if not r:
        return "–"
    return f"{'never' if r['epoch'] is None else r['epoch']} ({r['reached']} of {r['n']} seeds)"


def _the(key: str) -> str:
    return ("the " if key in NON_LEARNERS or key.endswith(".prior") else "") + label(key)


def answer(md: ModeData, s: Mapping[str, Any], ipk: str) -> str:
    """The one sentence: against which learning baselines IPK-MBPO (`ipk`) is ahead at some epoch,
    when that lead ends, and against which it never is, with the all-epoch (AUC) differences."""
    comps = [c for c in s["paired"].values() if c["a"] == ipk and c["baseline"] in LEARNERS and c["all_epochs"]]
    name = label(ipk)
    head = f"{md.label} ({md.mode}), {name}, epochs {_range(md.epochs)}"
    if not comps:
        return f"{head}: no learning baseline to compare with."

    def auc(c):
        d = c["all_epochs"]
        return f"{_num(d['mean'], signed=True)} over all epochs, {d['ahead']} of {d['n']} seeds ahead"

    faster = [c for c in comps if not c["lead"]["never_ahead"]]
    slower = [c for c in comps if c["lead"]["never_ahead"]]
    parts = []
    for c in faster:
        ld = c["lead"]
        when = "ahead to the last epoch" if ld["ends"] is None else f"its lead ends at epoch {ld['ends']}"
        first = ld["ahead_epochs"][0]
        parts.append(f"{label(c['b'])} (first ahead at epoch {first}; {when}; {auc(c)})")
    text = f"{head}: {name} learns faster than " + ("; ".join(parts) if parts else "none of the learning baselines")
    if slower:
        text += (
            (" but" if parts else ": it is")
            + " never ahead of "
            + "; ".join(
                f"{label(c['b'])} ({auc(c)}"
                + (f"; {label(c['b'])} ahead from epoch {c['lead']['behind_from']}" if c["lead"]["behind_from"] else "")
                + ")"
                for c in slower
            )
        )
    return text + "."


def side_by_side(md: ModeData, s: Mapping[str, Any]) -> list[str]:
    """IPK-MBPO minus each baseline, H̄=−2 and H̄=−4 side by side."""
    by = {(c["a"], c["baseline"]): c for c in s["paired"].values()}
    ipks = [ipk for ipk, _ in IPK if ipk in md.variants]
    if not by or not ipks:
        return []
    win, all_ = _range(md.window), _range(md.epochs)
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
                else [_cell(c["all_epochs"]), _cell(c["window"]), _lead_text(c["lead"], label(c["b"]))]
            )
        rows.append(row)
    return [
        f"### IPK-MBPO minus X ({md.label}): deterministic evaluation return, mean over seeds of the per-seed "
        f"difference [95% CI] (seeds ahead); positive = IPK-MBPO better",
        "",
        *_table(header, rows),
        "",
    ]


def variant_table(md: ModeData, s: Mapping[str, Any], keys: Sequence[str]) -> list[str]:
    """Each series' return (all epochs = its AUC per epoch, and the last window), IQM, completion
    rate, waypoints and when it reaches the basic controller's and the prior's level."""
    win = f"epochs {_range(md.window)}"
    lv = s.get("levels", {})
    rows = []
    for key in keys:
        r = s["headline"][key]
        iq = r["iqm_window"]
        iq_text = "–" if not iq or not iq["n"] else f"{_ci({'mean': iq['iqm'], **iq})} ({iq['episodes']} ep.)"
        rows.append(
            [
                label(key),
                f"`{key}`",
                _ci(r["return_all"]),
                _ci(r["return_window"]),
                iq_text,
                _num(r["completion_rate_all"], 2),
                _num(r["completion_rate_window"], 2),
                _num(r["waypoints_window"], 1),
                _reach_text(r["reach"].get("basic")),
                _reach_text(r["reach"].get("prior")),
                str(r["n_seeds"]),
            ]
        )
    return _table(
        [
            "variant",
            "name",
            f"mean return (AUC per epoch), epochs {_range(md.epochs)}",
            f"mean return, {win}",
            f"IQM return, {win}",
            f"completion rate, epochs {_range(md.epochs)}",
            f"completion rate, {win}",
            f"waypoints, {win}",
            f"reaches basic's level ({_num(lv.get('basic'))}) at epoch",
            f"reaches the prior's level ({_num(lv.get('prior'))}) at epoch",
            "n seeds",
        ],
        rows,
    ) + [""]


def paired_table(md: ModeData, comps: Iterable[Mapping[str, Any]]) -> list[str]:
    rows = [
        [c["label"], _cell(c["window"]), _cell(c["all_epochs"]), _lead_text(c["lead"], label(c["b"]))] for c in comps
    ]
    header = [
        "comparison",
        f"difference, epochs {_range(md.window)} [95% CI] (seeds ahead)",
        f"difference, epochs {_range(md.epochs)} (AUC) [95% CI] (seeds ahead)",
        "lead ends",
    ]
    return _table(header, rows) + [""] if rows else []


def by_epoch_table(md: ModeData, comps: Sequence[Mapping[str, Any]]) -> list[str]:
    """The paired differences at each epoch alone (the rows `lead` reads)."""
    rows = [[str(e)] + [_cell(c["by_epoch"].get(str(e))) for c in comps] for e in _every(md.epochs)]
    return _table(["epoch"] + [c["label"] for c in comps], rows) + [""] if comps else []


def means_table(md: ModeData, means: Mapping[str, Any], digits: int = 1) -> list[str]:
    keys = list(means)
    if not keys:
        return []
    rows = [[str(e)] + [_num(means[k]["by_epoch"][str(e)], digits) for k in keys] for e in md.epochs]
    rows.append(["**mean**"] + [f"**{_num(means[k]['mean'], digits)}**" for k in keys])
    return _table(["epoch"] + [label(k) for k in keys], rows) + [""]


def headline_keys(md: ModeData) -> list[str]:
    """The headline's series: IPK-MBPO, the baselines and PILCO at both target entropies."""
    wanted = {*(ipk for ipk, _ in IPK), *(b + sfx for b in BASELINES for _, sfx in IPK), prior_key(md)}
    return [k for k in series_keys(md) if k in wanted]


def definitions(md: ModeData) -> str:
    return (
        f"Deterministic evaluation after every epoch; {_epoch_note(md)}. Seeds are paired across variants "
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
    wtext = f"epochs {_range(md.window)}"
    lines += [definitions(md), ""]
    lines += [
        f"**Does IPK-MBPO learn faster than the alternatives, and for how long?** {t}" for t in s["answer"].values()
    ]
    lines += [""] + side_by_side(md, s)
    lines += [
        f"### Headline ({md.label}): better = higher return / higher completion rate / more waypoints / an "
        f"earlier epoch; epochs {_range(md.epochs)}, window {wtext}",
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
            size = _num(abs(w["mean"]))
            average = (
                "level with it on average"
                if size == _num(0.0)
                else f"on average {'ahead of' if w['mean'] > 0 else 'behind'} it by {size}"
            )
            stays = (
                f"it is ahead from epoch {ld['ahead_from']} to the last"
                if ld["ahead_from"] is not None
                else "it is not ahead (95% CI above 0) at every epoch to the last from any epoch on"
            )
            lines.append(
                f"- Over {wtext}, the actor alone is ahead of {_the(c['b'])} in {w['ahead']} of {w['n']} "
                f"seeds; {average} (95% CI of the difference {_ci(w, signed=True).split(' ', 1)[1]}); {stays}."
            )
        lines.append("")
    lines += diagnostics_lines(md, s.get("diagnostics"))
    if s["per_epoch"]:
        lines += [
            f"### Mean evaluation return per epoch ({md.label}), mean over seeds; better = higher; "
            f"epochs {_range(md.epochs)} only",
            "",
            *means_table(md, s["per_epoch"]),
        ]
    return lines


def diagnostics_lines(md: ModeData, d: Mapping[str, Any] | None) -> list[str]:
    """The model's diagnostics and the critic's bias, early → late (`diagnostics`)."""
    if not d or not (d["model"] or d["q_bias"]):
        return []
    span = f"epochs {_range(range(d['early'][0], d['early'][1] + 1))} → {_range(range(d['late'][0], d['late'][1] + 1))}"
    arrow = lambda m: f"{_num(m['early'], 2)} → {_num(m['late'], 2)}" if m else "—"  # noqa: E731
    lines = []
    if d["model"]:
        lines += [
            f"### The model along the rollouts ({md.label}): mean over seeds, {span}. Error: the model's "
            "open-loop image-position error h steps ahead on real steps it has not trained on (lower = a "
            "better model); spread: the elites' disagreement at step h of the run's own rollouts (lower = "
            "the rollouts nearer the model's data); terminated: the share of branches a predicted "
            "out-of-view ended",
            "",
            *_table(
                ["variant"] + [c.replace("model_", "").replace("rollout_", "") for c in MODEL_COLUMNS],
                [
                    [label(k)] + [arrow(row.get(c)) for c in MODEL_COLUMNS]
                    for k, row in sorted(d["model"].items(), key=lambda kv: _order(kv[0]))
                ],
            ),
            "",
        ]
    if d["q_bias"]:
        lines += [
            f"### The critic at the evaluation's first states ({md.label}): Q − the discounted return that "
            f"followed, mean over seeds and episodes, {span} (0 = unbiased; > 0 = it over-estimates the policy)",
            "",
            *_table(["series", "Q − return"], [[label(k), arrow(m)] for k, m in d["q_bias"].items()]),
            "",
        ]
    return lines


def render_headline(data: Mapping[str, ModeData], summary: Mapping[str, Any], rec: Mapping[str, Any]) -> str:
    """headline.md: per mode the answer, IPK-MBPO minus each baseline (both target entropies side
    by side) and each headline variant's numbers."""
    lines = [
        "# IPK-MBPO against the alternatives: the headline",
        "",
        "Generated by experiments/report.py from the per-seed logs (<mode>/<variant>/seed<k>.csv); the full "
        "set is in paper_tables.md.",
        "",
    ]
    for mode, md in data.items():
        s = summary[mode]
        lines += [f"## {md.label} ({mode})", "", *record_lines(rec[mode]), ""]
        if not md.epochs:
            lines += ["No epoch is logged by every variant: no statistics.", ""]
            continue
        lines += [
            f"**Does IPK-MBPO learn faster than the alternatives, and for how long?** {t}" for t in s["answer"].values()
        ]
        lines += ["", *side_by_side(md, s)]
        lines += [f"### Each variant ({md.label}): higher is better, an earlier epoch is better", ""]
        lines += variant_table(md, s, headline_keys(md))
        lines += [definitions(md), ""]
    missing = [MODES[m] for m in MODES if m not in data]
    if missing:
        lines += [f"No runs for {', '.join(missing)}.", ""]
    return "\n".join(lines)


# -------------------------------------------------------------------------------- figures
def _figure(height: float = 4.0, width: float = 7.0):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig, fig.subplots()


def _save(fig, stem: pathlib.Path) -> list[pathlib.Path]:
    """`stem`.png (200 dpi) and `stem`.pdf, cropped to everything drawn (the legend below the axes
    included); the crop is measured once for both (bbox_inches="tight" would draw each twice)."""
    box = fig.get_tightbbox(fig.canvas.get_renderer()).padded(0.08)
    paths = []
    # no creation date in the PDF: the same record redraws the same bytes
    for suffix, dpi, metadata in ((".png", 200, None), (".pdf", None, {"CreationDate": None})):
        path = stem.with_suffix(suffix)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        try:
            fig.savefig(tmp, format=suffix[1:], dpi=dpi or "figure", bbox_inches=box, metadata=metadata)
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
        paths.append(path)
    return paths


def _style(ax, ylabel: str, xlabel: str = "environment steps") -> None:
    if xlabel == "environment steps":
        from matplotlib.ticker import FuncFormatter

        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v / 1000:g}k" if v else "0"))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, lw=0.5)
    ax.spines[["top", "right"]].set_visible(False)


def _legend_below(ax, n: int) -> None:
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.17), ncol=min(3, max(1, n)), frameon=False, fontsize="small")


def _has_data(md: ModeData, key: str, stat: str) -> bool:
    vals = values(md, key, stat)
    return vals is not None and bool(np.isfinite(vals).any())


class Figures:
    def __init__(
        self, data: Mapping[str, ModeData], summary: Mapping[str, Any], out: pathlib.Path, n_boot: int, seed: int
    ):
        self.data, self.summary, self.out, self.n_boot, self.seed = data, summary, out, n_boot, seed
        self.captions: list[tuple[str, str]] = []
        self.written: list[pathlib.Path] = []

    @staticmethod
    def xs(md: ModeData, keys: Iterable[str]) -> tuple[dict[str, np.ndarray], str]:
        """Per series the x of each common epoch: its variant's env steps (mean over seeds), or the
        epoch numbers for all of them where one variant did not log env_steps."""
        xs = {}
        for key in keys:
            steps = md.variants[split(key)[0]].matrix("env_steps", md.epochs)
            if steps is None:
                break
            with np.errstate(all="ignore"), _quiet():
                x = np.nanmean(steps, axis=0)
            if not np.all(np.isfinite(x)):
                break
            xs[key] = x
        else:
            return xs, "environment steps"
        return {key: np.asarray(md.epochs, float) for key in keys}, "epoch"

    def curves(self, md: ModeData, ax, keys: Sequence[str], stat: str) -> tuple[list[str], dict[str, int], str]:
        drawn, ns = [], {}
        xs, xlabel = self.xs(md, keys)
        for key in keys:
            vals = values(md, key, stat)
            if vals is None or not np.isfinite(vals).any():
                continue
            rows = vals[np.isfinite(vals).any(axis=1)]
            x = xs[key]
            mean, low, high = mean_band(rows, _rng(self.seed, md.mode, "band", key, stat), self.n_boot)
            ax.plot(x, mean, linestyle(key), color=colour(key), lw=1.7, label=f"{label(key)} (n = {len(rows)})")
            ax.fill_between(x, low, high, color=colour(key), alpha=0.15, lw=0)
            drawn.append(key)
            ns[key] = len(rows)
        return drawn, ns, xlabel

    def _caption(self, stem: str, md: ModeData, text: str, ns: Mapping[str, int]) -> None:
        counts = sorted(set(ns.values()))
        n_text = (
            f"n = {counts[0]} seeds"
            if len(counts) == 1
            else "n seeds per series: " + ", ".join(f"{label(k)} {n}" for k, n in ns.items())
        )
        self.captions.append(
            (stem, f"{md.label} ({md.mode}). {text} {n_text}; epochs {_range(md.epochs)} (the common epoch range).")
        )

    def line_figure(
        self,
        md: ModeData,
        name: str,
        keys: Sequence[str],
        stat: str,
        title: str,
        ylabel: str,
        what: str,
        needs: Sequence[str] | None = None,
    ) -> None:
        """One question: `keys`' curves of `stat`; drawn only if one of `needs` (default: any of the
        keys but the non-learning controllers) has the data."""
        keys = [k for k in keys if split(k)[0] in md.variants]
        needs = [k for k in keys if k not in NON_LEARNERS] if needs is None else needs
        if not md.epochs or not any(k in keys and _has_data(md, k, stat) for k in needs):
            return
        fig, ax = _figure()
        drawn, ns, xlabel = self.curves(md, ax, keys, stat)
        _style(ax, ylabel, xlabel)
        if stat.endswith("rate"):
            ax.set_ylim(-0.03, 1.03)  # a share: the whole 0..1 scale
        ax.set_title(f"{md.label}: {title}", fontsize="medium", pad=10)
        _legend_below(ax, len(drawn))
        stem = f"{md.mode}_{name}"
        self.written += _save(fig, self.out / stem)
        styles = [
            ("dashed: the H̄=−4 variants", any(k.partition(".")[0].endswith("_te4") for k in drawn)),
            ("dashed: the non-learning controllers", any(k in NON_LEARNERS for k in drawn)),
            ("dotted: the actor alone", any(k.endswith(".actor") for k in drawn)),
        ]
        styles_text = "; ".join(s for s, on in styles if on)
        self._caption(
            stem,
            md,
            f"{what} Lines: the mean over seeds at each epoch's evaluation; shaded: "
            f"percentile bootstrap 95% band of that mean (seeds resampled with replacement, "
            f"{self.n_boot} resamples)" + (f"; {styles_text}." if styles_text else "."),
            ns,
        )

    def q_vs_mc(self, md: ModeData) -> None:
        """One panel per learner variant: the critic's Q(s₀, a₀) (solid) and the discounted return
        that followed (dashed), on one shared symlog y axis."""
        keys = [
            k
            for k in md.variants
            if k not in NON_LEARNERS and any(_has_data(md, k, c) for c in ("eval_q0", "eval_mc_return0"))
        ]
        if not keys or not md.epochs:
            return
        import matplotlib
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.lines import Line2D

        matplotlib.use("Agg")
        cols = min(4, len(keys))
        rows_n = math.ceil(len(keys) / cols)
        height = 2.5 * rows_n + 0.7
        fig = Figure(figsize=(2.9 * cols + 0.8, height))
        FigureCanvasAgg(fig)
        axes = np.atleast_1d(fig.subplots(rows_n, cols, sharex=True, sharey=True, squeeze=False)).ravel()
        fig.subplots_adjust(top=1 - 0.7 / height, bottom=0.75 / height, hspace=0.35 * 3.2 / 2.5, wspace=0.08)
        ns, scale = {}, []
        xs, xlabel = self.xs(md, keys)
        for ax, key in zip(axes, keys):
            for column, style in (("eval_q0", "-"), ("eval_mc_return0", "--")):
                vals = values(md, key, column)
                if vals is None or not np.isfinite(vals).any():
                    continue
                rows = vals[np.isfinite(vals).any(axis=1)]
                mean, low, high = mean_band(rows, _rng(self.seed, md.mode, "band", key, column), self.n_boot)
                ax.plot(xs[key], mean, style, color=colour(key), lw=1.5)
                ax.fill_between(xs[key], low, high, color=colour(key), alpha=0.15, lw=0)
                ns[key] = max(ns.get(key, 0), len(rows))
                if column == "eval_mc_return0":
                    scale.append(np.abs(rows[np.isfinite(rows)]))
            ax.set_title(f"{label(key)} (n = {ns.get(key, 0)})", fontsize="small")
        for ax in axes[len(keys) :]:
            ax.set_visible(False)
        mags = np.concatenate(scale) if scale else np.zeros(0)
        mags = mags[mags > 0]
        linthresh = 10.0 ** math.floor(math.log10(np.median(mags))) if len(mags) else 1.0
        for i, ax in enumerate(axes[: len(keys)]):
            ax.set_yscale("symlog", linthresh=linthresh)
            _style(
                ax,
                "value at the start states\n(symlog)" if i % cols == 0 else "",
                xlabel if i >= len(keys) - cols else "",
            )
            ax.tick_params(labelbottom=i >= len(keys) - cols)
        fig.suptitle(
            f"{md.label}: critic estimate Q(s₀, a₀) vs the discounted return that followed (closer is better)",
            fontsize="medium",
        )
        handles = [
            Line2D([], [], color="0.3", ls="-", label="Q(s₀, a₀), critic estimate"),
            Line2D([], [], color="0.3", ls="--", label="discounted return that followed (MC)"),
        ]
        fig.legend(
            handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=2, frameon=False, fontsize="small"
        )
        stem = f"{md.mode}_q_vs_mc"
        self.written += _save(fig, self.out / stem)
        self._caption(
            stem,
            md,
            f"One panel per learner variant. Solid: the critic's Q(s₀, a₀) at the evaluation "
            f"start states; dashed: the discounted Monte-Carlo return that followed. Shared "
            f"symlog y axis (linear within ±{linthresh:g}), since Q can diverge by orders of "
            f"magnitude. Mean over seeds with a percentile bootstrap 95% band (seeds "
            f"resampled, {self.n_boot} resamples).",
            ns,
        )

    def lead_figure(self, md: ModeData, ipk: str, suffix: str) -> None:
        """IPK-MBPO minus each baseline at each epoch alone, with its paired 95% CI: for how long is
        it ahead?"""
        comps = [c for c in self.summary.get(md.mode, {}).get("paired", {}).values() if c["a"] == ipk]
        comps = [c for c in comps if any(d and d["n"] for d in c["by_epoch"].values())]
        if not comps:
            return
        fig, ax = _figure()
        x = np.asarray(md.epochs, float)
        ns = {}
        for c in comps:
            rows = [c["by_epoch"].get(str(e)) or {"n": 0} for e in md.epochs]
            mean, low, high = (np.array([d[k] if d["n"] else math.nan for d in rows]) for k in ("mean", "low", "high"))
            ns[c["b"]] = max(d["n"] for d in rows)
            ax.plot(
                x, mean, linestyle(c["b"]), color=colour(c["b"]), lw=1.7, label=f"− {label(c['b'])} (n = {ns[c['b']]})"
            )
            ax.fill_between(x, low, high, color=colour(c["b"]), alpha=0.15, lw=0)
        ax.axhline(0.0, color="k", lw=0.8, ls=":")
        _style(ax, f"{label(ipk)} minus X, evaluation return\n(positive = {label(ipk)} better)", "epoch")
        ax.set_title(f"{md.label}: for how long is {label(ipk)} ahead?", fontsize="medium", pad=10)
        _legend_below(ax, len(comps))
        stem = f"{md.mode}_lead{suffix}"
        self.written += _save(fig, self.out / stem)
        ends = "; ".join(f"{label(c['b'])}: {_lead_text(c['lead'], label(c['b']))}" for c in comps)
        self._caption(
            stem,
            md,
            f"At each epoch, the mean over seeds of {label(ipk)}'s evaluation return minus X's on the same "
            f"routes (seed k of both), shaded: the percentile bootstrap 95% CI of that paired difference "
            f"(seeds resampled, {self.n_boot} resamples). Ahead at an epoch: the band lies above 0; the lead "
            f"ends at the first epoch from which it never does again. Lead ends: {ends}.",
            ns,
        )

    def forest(self, md: ModeData) -> None:
        s = self.summary.get(md.mode, {})
        rows = [(r["label"], r["b"], r["window"]) for r in s.get("paired", {}).values()]
        rows += [(r["label"], r["b"], r["window"]) for r in s.get("actor_alone", {}).values()]
        rows = [r for r in rows if r[2] and r[2]["n"] and math.isfinite(r[2]["mean"])]
        if not rows:
            return
        fig, ax = _figure(height=0.9 + 0.42 * len(rows), width=7.5)
        ys = np.arange(len(rows))[::-1]
        for y, (text, b, d) in zip(ys, rows):
            ax.errorbar(
                [d["mean"]],
                [y],
                xerr=[[d["mean"] - d["low"]], [d["high"] - d["mean"]]],
                fmt="o",
                color=colour(b),
                ecolor=colour(b),
                capsize=3,
                lw=1.5,
            )
        ax.axvline(0.0, color="k", lw=0.8, ls=":")
        ax.set_yticks(ys, [t for t, _, _ in rows], fontsize="small")
        ax.set_ylim(-0.7, len(rows) - 0.3)
        trans = ax.get_yaxis_transform()
        for y, (_, _, d) in zip(ys, rows):
            ax.text(1.01, y, f"{d['ahead']}/{d['n']} seeds ahead", transform=trans, va="center", fontsize="small")
        _style(ax, "", "paired difference in evaluation return (positive = first named better)")
        ax.grid(axis="y", visible=False)
        win = md.window
        ax.set_title(f"{md.label}: paired differences over epochs {_range(win)}", fontsize="medium", pad=10)
        stem = f"{md.mode}_paired_diff"
        self.written += _save(fig, self.out / stem)
        ns = {b: d["n"] for _, b, d in rows}
        self._caption(
            stem,
            md,
            f"Per comparison A − B, the mean over seeds of the per-seed difference in "
            f"evaluation return averaged over epochs {_range(win)} (seed k of both variants "
            f"saw the same evaluation routes), with its percentile bootstrap 95% CI (seeds "
            f"resampled, {self.n_boot} resamples); right: seeds with a positive difference.",
            ns,
        )

    def draw(self) -> None:
        for md in self.data.values():
            self.line_figure(
                md,
                "return_vs_baselines",
                MAIN,
                "return",
                "IPK-MBPO against the baselines (H̄=−2)",
                RETURN_AXIS,
                "Deterministic evaluation return of IPK-MBPO and the baselines with "
                "target entropy H̄=−2, with the non-learning controllers.",
            )
            self.line_figure(
                md,
                "return_te4",
                TE4,
                "return",
                "IPK-MBPO against the baselines (H̄=−4)",
                RETURN_AXIS,
                "As the H̄=−2 figure, with the target-entropy −4 variants.",
                needs=[k for k in TE4 if k.endswith("_te4")],
            )
            self.line_figure(
                md,
                "completion_rate",
                MAIN,
                "completion_rate",
                "share of evaluation routes completed",
                "completion rate (0–1, higher is better)",
                "Share of evaluation episodes that completed the route.",
            )
            self.line_figure(
                md,
                "waypoints",
                MAIN,
                "waypoints",
                "waypoints centred per evaluation episode",
                "waypoints centred (more is better)",
                "Mean waypoints centred per evaluation episode.",
            )
            for ipk, suffix in IPK:
                self.lead_figure(md, ipk, suffix)
            self.line_figure(
                md,
                "actor_alone",
                ("ipk", "ipk.actor", prior_key(md) or "prior", "sac_matched"),
                "return",
                "does the learned actor alone beat the prior and SAC matched?",
                RETURN_AXIS,
                "IPK-MBPO's fused controller and its learned actor alone (dotted), against the "
                "prior as executed and SAC with IPK-MBPO's learner (SAC matched).",
                needs=("ipk.actor",),
            )
            self.line_figure(
                md,
                "ablations",
                ("ipk", *ABLATIONS),
                "return",
                "what do the update-time KL and the learned ζ_bas add?",
                RETURN_AXIS,
                "IPK-MBPO against its ablations: the KL frozen into the stored reward (stored KL), "
                "ζ_bas fixed at 1, and MBPO's rollout length and real ratio.",
                needs=ABLATIONS,
            )
            ipks = [k for k in ("ipk", "ipk_te4", *ABLATIONS) if k in md.variants]
            self.line_figure(
                md,
                "zeta_bas",
                ipks,
                "zeta_bas",
                "how much does IPK-MBPO lean on the prior?",
                "ζ_bas, the prior's weight (1 = prior alone, 0 = actor alone)",
                "ζ_bas, the prior's weight in the fused controller, at the end of each epoch's training.",
            )
            self.line_figure(
                md,
                "kl",
                ipks,
                "kl",
                "how far is the actor from the prior?",
                "KL(G_bas ‖ G_gau) (lower = actor nearer the prior)",
                "The KL divergence of the actor's Gaussian from the prior's, mean over each epoch's steps.",
            )
            self.q_vs_mc(md)
            self.forest(md)


# ----------------------------------------------------------------------------------- write
def _jsonable(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def _write(path: pathlib.Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_report(out: pathlib.Path, n_boot: int = N_BOOT, seed: int = 0, figures: bool = True) -> None:
    """Read <out>/<mode>/<variant>/seed<k>.csv and write headline.md, paper_tables.md,
    paper_summary.json and (with `figures`) the figures and figures.md into `out`. Raises NoRuns
    when there is no such CSV."""
    out = pathlib.Path(out)
    data = load(out)
    rec = record(out, data)
    summary = {mode: {**mode_summary(md, n_boot, seed), "record": rec[mode]} for mode, md in data.items()}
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
    _write(out / "paper_tables.md", "\n".join(lines))
    _write(out / "headline.md", render_headline(data, summary, rec))
    _write(out / "paper_summary.json", json.dumps(_jsonable(summary), indent=1, ensure_ascii=False) + "\n")
    if figures:
        figs = Figures(data, summary, out, n_boot, seed)
        figs.draw()
        text = ["# Figures", "", "Each figure is <name>.png (200 dpi) and <name>.pdf.", ""]
        text += [f"- **{stem}**: {caption}" for stem, caption in figs.captions]
        _write(out / "figures.md", "\n".join(text) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--out",
        type=pathlib.Path,
        default=DEFAULT_OUT,
        help="folder with <mode>/<variant>/seed<k>.csv; the report is written there",
    )
    parser.add_argument("--n-boot", type=int, default=N_BOOT, help="bootstrap resamples per statistic")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap generators")
    parser.add_argument("--no-figures", action="store_true", help="tables and summary only")
    args = parser.parse_args(argv)
    try:
        write_report(args.out, n_boot=args.n_boot, seed=args.seed, figures=not args.no_figures)
    except NoRuns as e:
        print(f"report.py: error: {e}", file=sys.stderr)
        raise SystemExit(2)
    print(f"wrote {args.out / 'headline.md'}, paper_tables.md, paper_summary.json, figures.md and figures")


if __name__ == "__main__":
    main()
