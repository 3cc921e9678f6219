"""What the prior does, measured: three questions the comparison raises, each answered with paired
percentile-bootstrap CIs over seeds (experiments/paper_report/statistics.py) and one figure.

  python experiments/prior_questions.py [--variants experiments/results/paper/variants_a6e7f04]
      [--sweep experiments/results/sweep_d0_zeta] [--record experiments/results/paper] [--n-boot 10000]

1. The actor on its own rollouts (--variants: ipk_actor_rollouts beside ipk, one program): the
   fused controller and the actor alone of ipk_actor_rollouts minus ipk's, and the actor alone
   minus the executed prior of its own run; figure <variants>/question_actor_rollouts.
2. Where MBPO at IPK-MBPO's rollouts goes wrong (--variants: mbpo_matched beside ipk): the
   model's open-loop error h = 1, 5, 10, 20 steps ahead and the share of rollout branches a
   predicted termination ended, by epoch, mbpo_matched minus ipk; figure <variants>/question_model.
3. D0 and ζ (--sweep: `python -m ipk_jax.sweep`'s run directory, Mode II): per configuration the
   final return (the last 5 epochs), the area under the curve (the mean over epochs), ζ_bas and the
   actor alone, each minus the default's (D0 = −1.5, the dual rule) on the same seeds; the lead
   over the record's MBPO (its own settings, Mode II, same seeds and so the same routes) over the
   last 5 epochs; the actor alone minus its run's prior; figure <sweep>/question_d0_zeta.

Writes the numbers to <folder>/questions.json and questions.md beside each figure. Imports no jax.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import pathlib
import sys

import numpy as np

EXPERIMENTS = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(EXPERIMENTS))

from paper_report.figures import _figure, _save  # noqa: E402
from paper_report.logs import ModeData, Variant, load, read_seed  # noqa: E402
from paper_report.statistics import N_BOOT, mean_band, paired_difference, rng_for  # noqa: E402

RESULTS = EXPERIMENTS / "results"
LAST = 5  # the last window, as the record's
HORIZONS = (1, 5, 10, 20)
POLICIES = {"fused": "eval_return", "actor alone": "eval_actor_return", "prior": "eval_prior_return"}
BAND = "the mean over seeds, shaded: its percentile bootstrap 95% band (seeds resampled)"


def fmt(d: dict | None, digits: int = 1) -> str:
    """'+12.3 [+1.0, +20.5] (4 of 5)' for a paired_difference result."""
    if not d or not d.get("n"):
        return "–"
    f = f"{{:+.{digits}f}}"
    return f"{f.format(d['mean'])} [{f.format(d['low'])}, {f.format(d['high'])}] ({d['ahead']} of {d['n']})"


def paired(a: np.ndarray, b: np.ndarray, n_boot: int, *name: str) -> dict:
    return paired_difference(a, b, rng_for(0, *name), n_boot)


def matrix(md: ModeData, variant: str, column: str, seeds: list[int]) -> np.ndarray:
    got = md.variants[variant].matrix(column, md.epochs, seeds)
    return np.full((len(seeds), len(md.epochs)), math.nan) if got is None else got


def band(ax, x, vals: np.ndarray, n_boot: int, label: str, style: str = "-", *name: str) -> None:
    mean, low, high = mean_band(vals, rng_for(0, "band", label, *name), n_boot)
    (line,) = ax.plot(x, mean, style, lw=1.4, label=label)
    ax.fill_between(x, low, high, color=line.get_color(), alpha=0.18, lw=0)


def _style(ax, ylabel: str, title: str) -> None:
    ax.set_xlabel("epoch (1,000 env steps each)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize="medium")
    ax.grid(alpha=0.3, lw=0.5)
    ax.spines[["top", "right"]].set_visible(False)


def write(folder: pathlib.Path, answers: dict, md_text: str) -> None:
    (folder / "questions.json").write_text(json.dumps(answers, indent=1, ensure_ascii=False) + "\n")
    (folder / "questions.md").write_text(md_text)


# ----------------------------------------------------------------------------- 1 and 2: the variants


def actor_rollouts(data: dict[str, ModeData], n_boot: int, out: pathlib.Path) -> tuple[dict, list[str]]:
    """ipk_actor_rollouts minus ipk (fused, actor alone), and the actor alone minus its run's prior,
    over all epochs and the last 5; figure: the actor alone of both and the prior by epoch."""
    res, lines = {}, ["## 1. The actor alone on its own rollouts: ipk_actor_rollouts against ipk", ""]
    lines += [
        "Paired by seed (one program, the same routes); positive = ipk_actor_rollouts higher; "
        "[95% CI] (seeds ahead of n).",
        "",
        "| mode | comparison | all epochs (AUC) | last 5 epochs |",
        "|---|---|---|---|",
    ]
    fig, axes = _figure(height=3.8, width=11.0)
    fig.clf()
    axes = fig.subplots(1, len(data), squeeze=False)[0]
    for ax, (mode, md) in zip(axes, data.items()):
        seeds = sorted(set(md.variants["ipk"].seeds) & set(md.variants["ipk_actor_rollouts"].seeds))
        last = slice(len(md.epochs) - LAST, None)
        rows = {
            "fused: actor_rollouts − ipk": ("ipk_actor_rollouts", "eval_return", "ipk", "eval_return"),
            "actor alone: actor_rollouts − ipk": (
                "ipk_actor_rollouts",
                POLICIES["actor alone"],
                "ipk",
                POLICIES["actor alone"],
            ),
            "actor alone − prior, actor_rollouts": (
                "ipk_actor_rollouts",
                POLICIES["actor alone"],
                "ipk_actor_rollouts",
                POLICIES["prior"],
            ),
            "actor alone − prior, ipk": ("ipk", POLICIES["actor alone"], "ipk", POLICIES["prior"]),
        }
        res[mode] = {"seeds": seeds, "epochs": [md.epochs[0], md.epochs[-1]]}
        for name, (va, ca, vb, cb) in rows.items():
            a, b = matrix(md, va, ca, seeds), matrix(md, vb, cb, seeds)
            got = {
                "auc": paired(a, b, n_boot, mode, name, "auc"),
                "last": paired(a[:, last], b[:, last], n_boot, mode, name, "last"),
            }
            res[mode][name] = got
            lines.append(f"| {md.label} | {name} | {fmt(got['auc'])} | {fmt(got['last'])} |")
        x = np.asarray(md.epochs)
        for variant, style in (("ipk", "-"), ("ipk_actor_rollouts", "--")):
            band(
                ax,
                x,
                matrix(md, variant, POLICIES["actor alone"], seeds),
                n_boot,
                f"actor alone, {variant}",
                style,
                mode,
            )
        band(ax, x, matrix(md, "ipk", POLICIES["prior"], seeds), n_boot, "prior as executed (ipk run)", ":", mode)
        for variant, style in (("ipk", "-"), ("ipk_actor_rollouts", "--")):
            band(ax, x, matrix(md, variant, POLICIES["fused"], seeds), n_boot, f"fused, {variant}", style, mode)
        _style(ax, "evaluation return (higher is better)", md.label)
    axes[0].legend(fontsize="x-small", frameon=False, loc="lower right")
    fig.suptitle(
        f"The actor alone when it learns on its own rollouts: {BAND}; n = {len(seeds)} seeds", fontsize="small"
    )
    _save(fig, out / "question_actor_rollouts")
    return res, lines + [""]


def model_along_rollouts(data: dict[str, ModeData], n_boot: int, out: pathlib.Path) -> tuple[dict, list[str]]:
    """mbpo_matched minus ipk: model_error_h* and rollout_terminated, over epochs 1-10, 11-20,
    21-30; figure: both by epoch."""
    columns = [f"model_error_h{h}" for h in HORIZONS] + ["rollout_terminated"]
    res, lines = {}, ["## 2. The model along the rollouts: mbpo_matched against ipk (k = 20, real ratio 0.05)", ""]
    lines += [
        "model_error_h: the model's open-loop image-position error h steps ahead on real steps it has "
        "not trained on (lower = a better model); terminated: the share of rollout branches a predicted "
        "out-of-view ended. mbpo_matched minus ipk, paired by seed, [95% CI] (seeds where mbpo_matched "
        "is higher, of n); means over the epochs named.",
        "",
        "| mode | column | ipk, epochs 1–30 | mbpo_matched, epochs 1–30 | 1–10 | 11–20 | 21–30 |",
        "|---|---|---|---|---|---|---|",
    ]
    fig, _ = _figure(height=3.0 * len(data), width=16.0)
    fig.clf()
    grid = fig.subplots(len(data), len(columns), squeeze=False)
    for row, (mode, md) in zip(grid, data.items()):
        seeds = sorted(set(md.variants["ipk"].seeds) & set(md.variants["mbpo_matched"].seeds))
        x = np.asarray(md.epochs)
        thirds = [np.flatnonzero((x > lo) & (x <= lo + 10)) for lo in (0, 10, 20)]
        res[mode] = {"seeds": seeds}
        for ax, column in zip(row, columns):
            a, b = matrix(md, "mbpo_matched", column, seeds), matrix(md, "ipk", column, seeds)
            got = {
                "ipk": float(np.nanmean(b)),
                "mbpo_matched": float(np.nanmean(a)),
                "by_third": [paired(a[:, t], b[:, t], n_boot, mode, column, str(i)) for i, t in enumerate(thirds)],
            }
            res[mode][column] = got
            digits = 3 if column == "rollout_terminated" else 2
            thirds_text = " | ".join(fmt(d, digits) for d in got["by_third"])
            lines.append(
                f"| {md.label} | {column} | {got['ipk']:.{digits}f} | {got['mbpo_matched']:.{digits}f} | {thirds_text} |"
            )
            band(ax, x, b, n_boot, "ipk", "-", mode, column)
            band(ax, x, a, n_boot, "mbpo_matched", "--", mode, column)
            terminated = column == "rollout_terminated"
            _style(ax, "share of branches" if terminated else "error (obs. units, log)", f"{md.label}: {column}")
            if not terminated:
                ax.set_yscale("log")
        row[0].legend(fontsize="x-small", frameon=False)
    fig.suptitle(
        f"The model along the rollouts, by epoch (lower is better in every panel): {BAND}; n = {len(seeds)} seeds",
        fontsize="small",
    )
    fig.tight_layout()
    _save(fig, out / "question_model")
    return res, lines + [""]


# ----------------------------------------------------------------------------- 3: the sweep


def sweep_data(sweep: pathlib.Path) -> tuple[ModeData, list[dict]]:
    """The sweep's configurations as a ModeData (variant = configuration), from summary.csv's
    configurations and their <config>/seed<k>/metrics.csv."""
    with open(sweep / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    configs = {}
    for r in rows:
        configs.setdefault(
            r["config"], {"config": r["config"], "d0": float(r["d0"]), "rule": r["zeta_rule"], "zeta": r["zeta"]}
        )
    variants = {}
    for name in configs:
        seeds = {int(p.name[4:]): read_seed(p / "metrics.csv") for p in sorted((sweep / name).glob("seed*"))}
        variants[name] = Variant(name, {k: s for k, s in seeds.items() if s.epochs})
    epochs = sorted(set.intersection(*[set(s.epochs) for v in variants.values() for s in v.seeds.values()]))
    return ModeData("distance", "Mode II (distance)", variants, epochs), list(configs.values())


def d0_zeta(sweep: pathlib.Path, record: pathlib.Path, n_boot: int) -> tuple[dict, list[str]]:
    md, configs = sweep_data(sweep)
    default = next(c["config"] for c in configs if c["rule"] != "fixed" and c["d0"] == -1.5)
    mbpo = load(record)["distance"].variants.get("mbpo")
    x = np.asarray(md.epochs)
    last = slice(len(x) - LAST, None)
    late = np.arange(len(x))[last]  # MBPO caught up by epoch 25 in the record: the lead late in the run
    res = {"default": default, "epochs": [md.epochs[0], md.epochs[-1]], "configs": {}}
    lines = [
        "## 3. D0 and ζ (Mode II): each configuration minus the default (D0 = −1.5, dual rule)",
        "",
        f"Paired by seed; [95% CI] (seeds where the configuration is higher, of n); last = epochs "
        f"{x[last][0]}–{x[-1]}. Lead over MBPO: the configuration minus the record's MBPO (its own "
        "settings, Mode II, the same seeds and so the same routes; commit eb9ab00) over the last 5 epochs, "
        "and the epochs among them whose paired CI lies above 0. Actor alone − prior: its run's own prior.",
        "",
        "| config | return, last 5 | Δ return, last 5 | Δ AUC | mean ζ_bas | Δ actor alone, last 5 | "
        "actor alone − prior, last 5 | − MBPO, last 5 (epochs ahead) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in configs:
        name = c["config"]
        seeds = sorted(set(md.variants[name].seeds) & set(md.variants[default].seeds))
        ret, ret0 = matrix(md, name, "eval_return", seeds), matrix(md, default, "eval_return", seeds)
        act, act0 = matrix(md, name, "eval_actor_return", seeds), matrix(md, default, "eval_actor_return", seeds)
        prior = matrix(md, name, "eval_prior_return", seeds)
        zeta = matrix(md, name, "zeta_bas", seeds)
        got = {
            **c,
            "seeds": seeds,
            "return_last": float(np.nanmean(ret[:, last])),
            "auc": float(np.nanmean(ret)),
            "mean_zeta_bas": float(np.nanmean(zeta)),
            "actor_last": float(np.nanmean(act[:, last])),
            "d_return_last": paired(ret[:, last], ret0[:, last], n_boot, name, "return_last"),
            "d_auc": paired(ret, ret0, n_boot, name, "auc"),
            "d_actor_last": paired(act[:, last], act0[:, last], n_boot, name, "actor_last"),
            "actor_minus_prior_last": paired(act[:, last], prior[:, last], n_boot, name, "actor_prior"),
        }
        if mbpo is not None and len(late):
            m = mbpo.matrix("eval_return", list(x[late]), [s for s in seeds if s in mbpo.seeds])
            mine = ret[[i for i, s in enumerate(seeds) if s in mbpo.seeds]][:, late]
            got["minus_mbpo_late"] = paired(mine, m, n_boot, name, "mbpo_late")
            per_epoch = [paired(mine[:, [j]], m[:, [j]], n_boot, name, "mbpo", str(j)) for j in range(len(late))]
            got["ahead_of_mbpo_epochs"] = [int(x[late][j]) for j, d in enumerate(per_epoch) if d["low"] > 0]
        res["configs"][name] = got
        ahead = got.get("ahead_of_mbpo_epochs")
        lines.append(
            f"| {name} | {got['return_last']:.1f} | {fmt(got['d_return_last'])} | {fmt(got['d_auc'])} | "
            f"{got['mean_zeta_bas']:.2f} | {fmt(got['d_actor_last'])} | {fmt(got['actor_minus_prior_last'])} | "
            f"{fmt(got.get('minus_mbpo_late'))} ({'none' if not ahead else ', '.join(map(str, ahead))}) |"
        )
    draw_sweep(md, configs, res, mbpo, n_boot, sweep)
    return res, lines + [""]


def draw_sweep(md: ModeData, configs: list[dict], res: dict, mbpo, n_boot: int, out: pathlib.Path) -> None:
    """Four panels over the configurations (D0 under the dual rule, then the fixed ζ): the return of
    the last 5 epochs, the AUC, the mean ζ_bas and the actor alone's return of the last 5 epochs,
    each the mean over seeds with its 95% CI; the prior and MBPO (the record's) as lines."""
    fig, _ = _figure(height=3.4, width=15.0)
    fig.clf()
    axes = fig.subplots(1, 4)
    names = [c["config"] for c in configs]
    x = np.arange(len(names))
    last = slice(len(md.epochs) - LAST, None)
    panels = (
        ("eval_return", last, "return, last 5 epochs (higher is better)"),
        ("eval_return", slice(None), "AUC: mean return over epochs (higher is better)"),
        ("zeta_bas", slice(None), "ζ_bas, mean over epochs"),
        ("eval_actor_return", last, "actor alone, last 5 epochs (higher is better)"),
    )
    prior = np.nanmean(
        [np.nanmean(matrix(md, n, "eval_prior_return", sorted(md.variants[n].seeds))[:, last]) for n in names]
    )
    for ax, (column, epochs, ylabel) in zip(axes, panels):
        for i, n in enumerate(names):
            per_seed = np.nanmean(matrix(md, n, column, sorted(md.variants[n].seeds))[:, epochs], axis=1)
            boot = per_seed[rng_for(0, "sweep", n, column).integers(0, len(per_seed), (n_boot, len(per_seed)))].mean(1)
            low, high = np.percentile(boot, [2.5, 97.5])
            colour = "C0" if configs[i]["rule"] != "fixed" else "C1"
            ax.errorbar(
                i,
                per_seed.mean(),
                [[per_seed.mean() - low], [high - per_seed.mean()]],
                fmt="o",
                color=colour,
                capsize=3,
            )
        if column != "zeta_bas":
            ax.axhline(prior, ls=":", color="k", lw=1, label="prior as executed")
            if mbpo is not None and column == "eval_return":
                m = mbpo.matrix("eval_return", md.epochs, sorted(mbpo.seeds))
                ax.axhline(np.nanmean(m[:, epochs]), ls="--", color="C3", lw=1, label="MBPO (record)")
        ax.set_xticks(x, [n.replace("_zeta", "\nζ=") for n in names], fontsize="x-small", rotation=45)
        ax.set_ylabel(ylabel, fontsize="small")
        ax.grid(alpha=0.3, lw=0.5)
        ax.spines[["top", "right"]].set_visible(False)
    axes[0].legend(fontsize="x-small", frameon=False)
    n = min(len(v.seeds) for v in md.variants.values())
    fig.suptitle(
        "IPK-MBPO over D0 (dual ζ rule, blue) and fixed ζ_bas (orange), Mode II: the mean over seeds with its "
        f"percentile bootstrap 95% CI (seeds resampled); n = {n} seeds, epochs {md.epochs[0]}–{md.epochs[-1]}",
        fontsize="small",
    )
    fig.tight_layout()
    _save(fig, out / "question_d0_zeta")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variants", type=pathlib.Path, default=RESULTS / "paper" / "variants_a6e7f04")
    p.add_argument("--sweep", type=pathlib.Path, default=RESULTS / "sweep_d0_zeta")
    p.add_argument("--record", type=pathlib.Path, default=RESULTS / "paper")
    p.add_argument("--n-boot", type=int, default=N_BOOT)
    args = p.parse_args(argv)
    if args.variants.is_dir():
        data = load(args.variants)
        one, lines1 = actor_rollouts(data, args.n_boot, args.variants)
        two, lines2 = model_along_rollouts(data, args.n_boot, args.variants)
        write(args.variants, {"actor_rollouts": one, "model": two}, "\n".join(["# Questions", "", *lines1, *lines2]))
        print(f"wrote {args.variants / 'questions.md'}")
    if (args.sweep / "summary.csv").is_file():
        three, lines3 = d0_zeta(args.sweep, args.record, args.n_boot)
        write(args.sweep, three, "\n".join(["# Questions", "", *lines3]))
        print(f"wrote {args.sweep / 'questions.md'}")


if __name__ == "__main__":
    main()
