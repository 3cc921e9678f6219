"""The report's statistics, pure numpy; every random draw from an explicit np.random.Generator."""

from __future__ import annotations

import math
import zlib
from typing import Any, Iterable, Sequence

import numpy as np

N_BOOT = 10_000
LEVEL = 0.95


def rng_for(seed: int, *keys: str) -> np.random.Generator:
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
    with np.errstate(all="ignore"), quiet():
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
    with np.errstate(all="ignore"), quiet():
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
    with np.errstate(all="ignore"), quiet():
        per_seed = np.nanmean(np.asarray(values, float), axis=1)
    per_seed = per_seed[np.isfinite(per_seed)]
    n = len(per_seed)
    if n == 0:
        return {"mean": math.nan, "low": math.nan, "high": math.nan, "n": 0}
    boot = per_seed[rng.integers(0, n, size=(n_boot, n))].mean(axis=1)
    low, high = _percentiles(boot, level)
    return {"mean": float(per_seed.mean()), "low": float(low), "high": float(high), "n": n}


class quiet:
    """Silence numpy's "Mean of empty slice" warnings (an all-NaN column is a NaN, on purpose)."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        return self._w.__exit__(*exc)


def settles(epochs: Sequence[int], flags: Iterable[bool]) -> int | None:
    """The first of `epochs` from which `flags` holds there and at every later epoch; None when it
    fails at the last one (or there is none)."""
    start = None
    for e, flag in zip(epochs, flags):
        start = (e if start is None else start) if flag else None
    return start


def seed_mean(x: np.ndarray | None) -> float:
    """The mean over seeds of each seed's mean over the columns of `x` (seeds, epochs); NaN when none."""
    if x is None:
        return math.nan
    with np.errstate(all="ignore"), quiet():
        per_seed = np.nanmean(x, axis=1)
    per_seed = per_seed[np.isfinite(per_seed)]
    return float(per_seed.mean()) if len(per_seed) else math.nan
