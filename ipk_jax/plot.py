"""Figures for a paper from the raw logs of runs: mean over seeds with a bootstrap 95% confidence band.

  python -m ipk_jax.plot RUN_DIR_OR_FOLDER... [--out FIG] [--y eval_return kl ...] [--d0 -1.5] [--raw]

A path is a run directory (its metrics.csv; seeds of one algorithm are grouped by their config), a
folder of run directories, a sweep's folder (<sweep>/d0-1.5_zeta0.2/seed<k>/metrics.csv) or a
comparison's (<out>/<variant>/seed<k>.csv, experiments/compare.py). Each --y gives FIG.pdf and a
200-dpi FIG.png (FIG-<y> when several). The x-axis is env steps; `eval_return` is the deterministic
evaluation return (IPK-MBPO: the fused controller, with the actor alone beside it), not the
exploration-inclusive training return; the KL plot marks −D0, the KL the ζ rule aims at.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ipk_jax.exits import fail
from ipk_jax.records import read_csv_rows

X = "env_steps"
NAMES = {"ipk": "IPK-MBPO", "sac": "SAC", "mbpo": "MBPO", "basic": "Basic controller", "pilco": "PILCO"}
VARIANTS = {  # experiments/compare.py's variants that are not an algorithm's defaults
    "ipk_stored": "IPK-MBPO (stored KL)",
    "ipk_zeta1": "IPK-MBPO (ζ_bas = 1)",
    "sac_g20": "SAC (G = 20)",
    "sac_ln": "SAC (LayerNorm critics)",
    "mbpo_ln": "MBPO (LayerNorm critics)",
    "mbpo_k20_rr005": "MBPO (k = 20, real ratio 0.05)",
    "mbpo_g5_ln_k1": "MBPO (k = 1, real ratio 0.05)",
    "mbpo_g5_ln_k5_rr05": "MBPO (k = 5, real ratio 0.5)",
}
COLOURS = {"IPK-MBPO": "C3", "SAC": "C0", "MBPO": "C2", "Basic controller": "0.45", "PILCO": "C4"}
RETURN = "return (sum of rewards per episode)"
LABELS = {  # y column -> axis label, with units
    "eval_return": f"evaluation {RETURN}",
    "eval_actor_return": f"evaluation {RETURN}",
    "train_return": f"training {RETURN}",
    "eval_task_length": "evaluation task length (control steps)",
    "train_task_length": "training task length (control steps)",
    "eval_waypoints": "waypoints reached per evaluation episode",
    "kl": "KL(G_bas ‖ G_gau) per epoch (nats)",
    "zeta_bas": "ζ_bas (weight of the prior, 0 to 1)",
    "eval_q0": "Q(s₀, a₀) at evaluation starts (return units)",
    "eval_mc_return0": "discounted return from s₀ (return units)",
}
ACTOR = "actor alone"
N_BOOT = 10_000


def label_of(name: str) -> str:
    """A legend entry for a variant, algorithm or sweep configuration name ("ipk", "d0-1.5_zeta0.2")."""
    if name in VARIANTS or name in NAMES:
        return VARIANTS.get(name) or NAMES[name]
    sweep = re.fullmatch(r"d0(-?[0-9.e+-]+?)(?:_zeta(.+))?", name)
    if sweep:
        d0, zeta = sweep.groups()
        return f"D0 = {float(d0):g}".replace("-", "−") + ("" if zeta is None else f", ζ = {zeta}")
    return name


SPARE_COLOURS = ("C1", "C4", "C5", "C6", "C8", "C9", "C7")


def fused_label(label: str) -> str:
    """The series an actor-alone series belongs to ("IPK-MBPO (actor alone)" -> "IPK-MBPO")."""
    return label[: -len(f" ({ACTOR})")] if label.endswith(f" ({ACTOR})") else label


def colours_for(labels: Sequence[str]) -> dict[str, str]:
    """A colour per legend entry: the algorithms' own (SAC blue, IPK-MBPO red, ...), spare ones for
    variants and sweep points in order; an actor-alone series shares its fused series' colour."""
    bases = [fused_label(label) for label in labels]
    taken = {COLOURS[base] for base in bases if base in COLOURS}  # no spare repeats an algorithm's own
    out, spare = {}, iter([c for c in SPARE_COLOURS if c not in taken] * 4)
    for label in labels:
        base = fused_label(label)
        if base not in out:
            out[base] = COLOURS.get(base) or next(spare)
        out[label] = out[base]
    return out


# ------------------------------------------------------------------------------ statistics
def bootstrap_band(values: np.ndarray, n_boot: int = N_BOOT, seed: int = 0, level: float = 0.95):
    """(mean, low, high) over the runs (rows of `values`, one column an x): the percentile bootstrap
    of the mean over runs resampled with replacement, from a numpy generator seeded `seed`. With one
    run the band is the line itself."""
    values = np.asarray(values, float)
    if values.ndim != 2 or values.shape[0] < 1:
        raise ValueError(f"values must be (runs, points) with at least one run, got shape {values.shape}")
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, values.shape[0], size=(n_boot, values.shape[0]))
    means = values[picks].mean(axis=1)
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(means, [tail, 100 - tail], axis=0)
    return values.mean(axis=0), low, high


# --------------------------------------------------------------------------------- curves of one run
# (Agg through matplotlib.figure.Figure: no pyplot global state, no display needed)


def save_figure(fig: Any, png_path: str | os.PathLike, dpi: int = 110) -> pathlib.Path:
    """Write the figure (PNG, or PDF for a .pdf path) to a temporary file, then rename it over the path."""
    path = pathlib.Path(png_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        fig.savefig(tmp, format="pdf" if path.suffix == ".pdf" else "png", dpi=dpi, bbox_inches="tight")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _series(rows: Iterable[Mapping[str, Any]], x: str, y: str) -> tuple[list[float], list[float]]:
    """(x, y) pairs of the rows where both are finite numbers, sorted by x (an epoch without a
    value, e.g. no episode ended in it, is left out rather than drawn as a gap)."""
    pts = sorted(
        (float(r[x]), float(r[y]))
        for r in rows
        if isinstance(r.get(x), (int, float)) and isinstance(r.get(y), (int, float)) and np.isfinite(r[y])
    )
    return [p[0] for p in pts], [p[1] for p in pts]


def plot_curves(
    csv_path: str | os.PathLike,
    png_path: str | os.PathLike,
    x: str = "env_steps",
    ys: Iterable[str] = ("eval_return",),
    title: str | None = None,
) -> pathlib.Path:
    """One panel per column of `ys` against `x` (own y scale each). Columns not logged yet are shown
    as empty panels rather than raising, so this can run every epoch from the start of training."""
    from matplotlib.figure import Figure

    rows = read_csv_rows(csv_path)
    ys = [ys] if isinstance(ys, str) else list(ys)
    fig = Figure(figsize=(6.4, 2.4 * max(len(ys), 1) + 0.6))
    axes = fig.subplots(max(len(ys), 1), 1, sharex=True, squeeze=False)[:, 0]
    for ax, y in zip(axes, ys):
        xs, vs = _series(rows, x, y)
        if xs:
            ax.plot(xs, vs, marker="." if len(xs) < 50 else None)
        else:
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
        ax.set_ylabel(y)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel(x)
    if title:
        fig.suptitle(title)
    return save_figure(fig, png_path)


def mean_spread(csv_paths: Iterable[str | os.PathLike], x: str, y: str) -> dict[str, Any]:
    """Mean, std, min and max of `y` over runs, on the union of their `x` values within the range all
    runs cover (runs are linearly interpolated onto it). Why: seeds of one config log at the same x
    except when a run stopped early; the common range keeps every point a mean over all runs."""
    grid, vals = aligned_runs(csv_paths, x, y)
    if not len(vals):
        return {**{k: np.zeros(0) for k in ("x", "mean", "std", "min", "max")}, "n": 0}
    return {"x": grid, "mean": vals.mean(0), "std": vals.std(0), "min": vals.min(0), "max": vals.max(0), "n": len(vals)}


def aligned_runs(csv_paths: Iterable[str | os.PathLike], x: str, y: str) -> tuple[np.ndarray, np.ndarray]:
    """(grid, values (runs, len(grid))): `y` of every run that logged it, linearly interpolated
    onto the union of their `x` values within the range all of them cover (see `mean_spread`)."""
    series = [_series(read_csv_rows(p), x, y) for p in csv_paths]
    series = [(np.asarray(a), np.asarray(b)) for a, b in series if len(a)]
    if not series:
        return np.zeros(0), np.zeros((0, 0))
    lo = max(a[0] for a, _ in series)
    hi = min(a[-1] for a, _ in series)
    grid = np.unique(np.concatenate([a for a, _ in series]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    return grid, np.stack([np.interp(grid, a, b) for a, b in series])


# --------------------------------------------------------------------------------- finding
def _d0_of(config: Mapping) -> float | None:
    d0 = config.get("ipk", {}).get("zeta", {}).get("d0") if config.get("algo") == "ipk" else None
    return None if d0 is None else float(d0)


def _run_label(run: pathlib.Path) -> tuple[str, float | None]:
    """Legend entry and D0 of a run directory, from its config.json (else its folder's name)."""
    config = run / "config.json"
    if not config.is_file():
        return label_of(run.parent.name if run.name.startswith("seed") else run.name), None
    saved = json.loads(config.read_text())
    algo = saved.get("algo", "")
    return NAMES.get(algo, algo or run.name), _d0_of(saved)


def find_runs(paths: Iterable[str | os.PathLike]) -> tuple[dict[str, list[pathlib.Path]], float | None]:
    """({legend entry: [metrics CSV of each seed]}, D0 where the runs have one) of run directories,
    folders of them, sweep folders and comparison folders. ValueError for a path with no CSV."""
    groups: dict[str, list[pathlib.Path]] = {}
    d0s = set()
    for path in map(pathlib.Path, paths):
        if path.is_file() and path.suffix == ".csv":
            groups.setdefault(label_of(path.parent.name), []).append(path)
        elif (path / "metrics.csv").is_file():
            label, d0 = _run_label(path)
            groups.setdefault(label, []).append(path / "metrics.csv")
            d0s.add(d0)
        elif path.is_dir() and (sub := sorted(p for p in path.iterdir() if p.is_dir())):
            found = False
            for child in sub:
                seeds = sorted(child.glob("seed*.csv")) or sorted(child.glob("seed*/metrics.csv"))
                if seeds:  # a comparison's variant or a sweep's configuration
                    groups.setdefault(label_of(child.name), []).extend(seeds)
                    found = True
                elif (child / "metrics.csv").is_file():
                    label, d0 = _run_label(child)
                    groups.setdefault(label, []).append(child / "metrics.csv")
                    d0s.add(d0)
                    found = True
            if not found:
                raise ValueError(f"{path}: no metrics.csv or seed*.csv in it or its sub-folders")
        else:
            raise ValueError(f"{path}: not a run directory, a folder of runs or a CSV")
    d0s.discard(None)
    return groups, (d0s.pop() if len(d0s) == 1 else None)


def aligned(csv_paths: Sequence[pathlib.Path], y: str, x: str = X):
    """(x grid, values (runs, points)) of `y` on the x values every run covers (see
    `mean_spread`), or None when no run has `y`."""
    grid, vals = aligned_runs(csv_paths, x, y)
    return None if vals.shape[0] == 0 else (grid, vals)


# --------------------------------------------------------------------------------- drawing
def save(fig, stem: pathlib.Path) -> list[pathlib.Path]:
    """`stem`.pdf and a 200-dpi `stem`.png, each written atomically."""
    return [save_figure(fig, stem.with_suffix(".pdf")), save_figure(fig, stem.with_suffix(".png"), dpi=200)]


def figure(
    series: Sequence[tuple[str, Sequence[pathlib.Path], str]],
    out: pathlib.Path,
    ylabel: str,
    title: str | None = None,
    hline: tuple[float, str] | None = None,
    raw: bool = False,
    seed: int = 0,
) -> list[pathlib.Path]:
    """One panel: per (legend entry, CSVs of its seeds, y column), the mean over seeds against env
    steps with its bootstrap 95% band (`raw`: every seed's curve too, thin); `hline` (value, label) a
    dashed reference line. Writes `out`.pdf and `out`.png; returns their paths."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter, ScalarFormatter

    drawn = [(label, got) for label, paths, y in series if (got := aligned(paths, y)) is not None]
    if not drawn:
        raise ValueError(f"none of the runs logged {sorted({y for _, _, y in series})}")
    fig = Figure(figsize=(5.6 if len(drawn) <= 4 else 7.6, 3.6), layout="constrained")
    ax = fig.subplots()
    colours = colours_for([label for label, _ in drawn])
    for label, (grid, vals) in drawn:
        mean, low, high = bootstrap_band(vals, seed=seed)
        style = "--" if label != fused_label(label) else "-"
        (line,) = ax.plot(grid, mean, style, color=colours[label], lw=1.6, label=f"{label} (n = {len(vals)})")
        ax.fill_between(grid, low, high, color=line.get_color(), alpha=0.18, lw=0)
        if raw:
            for v in vals:
                ax.plot(grid, v, style, color=line.get_color(), alpha=0.3, lw=0.5)
    if hline is not None:
        ax.axhline(hline[0], color="k", ls=":", lw=1.0, label=hline[1])
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v / 1000:g}k" if v else "0"))
    plain = ScalarFormatter(useOffset=False)  # ζ near 1 reads 0.9999, not "1e-5+9.999e-1"
    plain.set_scientific(False)
    ax.yaxis.set_major_formatter(plain)
    ax.grid(alpha=0.3, lw=0.5)
    ax.spines[["top", "right"]].set_visible(False)
    if len(ax.lines) > 4:  # many series: the legend beside the panel, not over the curves
        fig.legend(loc="outside right upper", fontsize="small", frameon=False)
    else:
        ax.legend(fontsize="small", frameon=False)
    if title:
        ax.set_title(title, fontsize="medium")
    return save(fig, out)


def series_for(groups: Mapping[str, Sequence[pathlib.Path]], y: str, actor: bool = True):
    """The series of `y` for every group; for eval_return the IPK-MBPO groups' actor alone too."""
    out = [(label, paths, y) for label, paths in groups.items()]
    if y == "eval_return" and actor:
        for label, paths in groups.items():
            if label == "IPK-MBPO" and aligned(paths, "eval_actor_return") is not None:
                out.append((f"{label} ({ACTOR})", paths, "eval_actor_return"))
    return out


def kl_line(d0: float | None):
    return None if d0 is None else (-d0, f"−D0 = {-d0:g} (the KL the ζ rule aims at)")


def plot_paths(paths, ys=("eval_return",), out=None, d0=None, raw=False, title=None) -> list[pathlib.Path]:
    """What the command does: one figure per y column of the runs found in `paths`."""
    groups, found_d0 = find_runs(paths)
    d0 = found_d0 if d0 is None else d0
    columns = set()
    for csvs in groups.values():
        for p in csvs:
            with open(p, encoding="utf-8") as f:
                columns.update(f.readline().strip().split(","))
    unknown = [y for y in ys if y not in columns]
    if unknown:
        raise ValueError(
            f"--y {' '.join(unknown)}: not logged by these runs; they have "
            f"{sorted(c for c in columns if c not in ('epoch', X))}"
        )
    out = pathlib.Path(out) if out is not None else pathlib.Path(paths[0]) / "figures" / "figure"
    written = []
    for y in ys:
        stem = out if len(ys) == 1 else out.with_name(f"{out.name}-{y}")
        written += figure(
            series_for(groups, y),
            stem,
            LABELS.get(y, y),
            title=title,
            hline=kl_line(d0) if y == "kl" else None,
            raw=raw,
        )
    return written


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="python -m ipk_jax.plot", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "paths", nargs="+", type=pathlib.Path, help="run directories, folders of them, sweep or comparison folders"
    )
    p.add_argument(
        "--out", type=pathlib.Path, default=None, help="figure path without suffix (default: PATH/figures/figure)"
    )
    p.add_argument("--y", nargs="+", default=["eval_return"], help="metrics columns to plot (default eval_return)")
    p.add_argument("--d0", type=float, default=None, help="D0 for the KL plot's line (default: from the runs' configs)")
    p.add_argument("--raw", action="store_true", help="draw every seed's curve too")
    p.add_argument("--title", default=None)
    args = p.parse_args(argv)
    try:
        written = plot_paths(args.paths, args.y, args.out, args.d0, args.raw, args.title)
    except ValueError as err:
        fail(err)
    print("wrote " + " ".join(map(str, written)))


if __name__ == "__main__":
    main()
