"""This project's SAC against Stable-Baselines3's SAC (defaults) on the same env, seeds and steps.

  python experiments/against_standard.py [--ours experiments/results/long_comparison]
                                         [--standard experiments/results/standard_sac]

Reads <ours>/<mode>/sac/seed*.csv (experiments/compare.py) and <standard>/<mode>/seed*.csv
(experiments/standard_sac.py) and writes <standard>/against_<mode>_<y>.pdf/.png (evaluation and
training return against env steps: every seed's raw curve, mean and bootstrap 95% band) and <standard>/against.md (the
per-epoch means over the epochs both have).
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

from ipk_jax.plot import LABELS, figure, mean_spread
from ipk_jax.records import atomic_write_text

MODES = {"tracking": "Mode I", "distance": "Mode II"}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ours", type=pathlib.Path, default=pathlib.Path("experiments/results/long_comparison"))
    p.add_argument("--standard", type=pathlib.Path, default=pathlib.Path("experiments/results/standard_sac"))
    args = p.parse_args()
    lines = []
    for mode, label in MODES.items():
        runs = {
            "ipk-jax sac": sorted((args.ours / mode / "sac").glob("seed*.csv")),
            "SB3 SAC": sorted((args.standard / mode).glob("seed*.csv")),
        }
        if not all(runs.values()):
            continue
        for y in ("eval_return", "train_return"):
            figure(
                [(name, paths, y) for name, paths in runs.items()],
                args.standard / f"against_{mode}_{y}",
                LABELS[y],
                title=f"ipk-jax SAC vs Stable-Baselines3 SAC ({label})",
                raw=True,
            )
            stats = {name: mean_spread(paths, "epoch", y) for name, paths in runs.items()}
            epochs = sorted(set(stats["ipk-jax sac"]["x"]) & set(stats["SB3 SAC"]["x"]))
            lines += [
                f"{label}, {y}, mean over seeds (min to max):",
                "",
                "| epoch | " + " | ".join(f"{n} (n={s['n']})" for n, s in stats.items()) + " |",
                "|---:|---:|---:|",
            ]
            for e in epochs:
                cells = []
                for s in stats.values():
                    i = int(np.flatnonzero(s["x"] == e)[0])
                    cells.append(f"{s['mean'][i]:.0f} ({s['min'][i]:.0f} to {s['max'][i]:.0f})")
                lines.append(f"| {int(e)} | " + " | ".join(cells) + " |")
            lines.append("")
    atomic_write_text(args.standard / "against.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
