"""The figures, one a question (<mode>_<question>.png at 200 dpi and .pdf), each with its caption."""

from __future__ import annotations

import math
import os
import pathlib
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .logs import ModeData
from .statistics import mean_band, quiet, rng_for
from .summary import prior_key, values
from .tables import epoch_range, lead_text
from .variants import ABLATIONS, IPK, MAIN, NON_LEARNERS, RETURN_AXIS, TE4, colour, label, linestyle, split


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
            with np.errstate(all="ignore"), quiet():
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
            mean, low, high = mean_band(rows, rng_for(self.seed, md.mode, "band", key, stat), self.n_boot)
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
            (
                stem,
                f"{md.label} ({md.mode}). {text} {n_text}; epochs {epoch_range(md.epochs)} (the common epoch range).",
            )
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
                mean, low, high = mean_band(rows, rng_for(self.seed, md.mode, "band", key, column), self.n_boot)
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
        ends = "; ".join(f"{label(c['b'])}: {lead_text(c['lead'], label(c['b']))}" for c in comps)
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
        ax.set_title(f"{md.label}: paired differences over epochs {epoch_range(win)}", fontsize="medium", pad=10)
        stem = f"{md.mode}_paired_diff"
        self.written += _save(fig, self.out / stem)
        ns = {b: d["n"] for _, b, d in rows}
        self._caption(
            stem,
            md,
            f"Per comparison A − B, the mean over seeds of the per-seed difference in "
            f"evaluation return averaged over epochs {epoch_range(win)} (seed k of both variants "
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


def draw(data: Mapping[str, ModeData], summary: Mapping[str, Any], out: pathlib.Path, n_boot: int, seed: int) -> str:
    """Every figure into `out`; returns figures.md, a caption per figure."""
    figs = Figures(data, summary, out, n_boot, seed)
    figs.draw()
    text = ["# Figures", "", "Each figure is <name>.png (200 dpi) and <name>.pdf.", ""]
    text += [f"- **{stem}**: {caption}" for stem, caption in figs.captions]
    return "\n".join(text) + "\n"
