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

The parts (statistics, the numbers, tables, the headline, figures) and the definitions of every
statistic are in experiments/paper_report/. An incomplete record (seeds, epochs or variants missing,
a CSV that cannot be read) is reported as far as it goes; what is missing is listed at the top of
each mode's tables and in headline.md.

The script does not import jax or ipk_jax: numpy and matplotlib only.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
from typing import Any, Mapping

import numpy as np
from paper_report.figures import draw
from paper_report.headline import answers, render_headline
from paper_report.logs import ModeData, NoRuns, load, record
from paper_report.statistics import N_BOOT
from paper_report.summary import mode_summary
from paper_report.tables import render_tables
from paper_report.variants import BESIDE

__all__ = ["BESIDE", "NoRuns", "main", "write_report"]

DEFAULT_OUT = pathlib.Path(__file__).resolve().parent / "results" / "paper"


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


def mode_report(md: ModeData, rec: Mapping[str, Any], n_boot: int, seed: int) -> dict[str, Any]:
    """One mode's summary: its numbers, the answer drawn from them, and what its record lacks."""
    s = mode_summary(md, n_boot, seed)
    if md.epochs:
        s["answer"] = answers(md, s)
    return {**s, "record": rec}


def write_report(out: pathlib.Path, n_boot: int = N_BOOT, seed: int = 0, figures: bool = True) -> None:
    """Read <out>/<mode>/<variant>/seed<k>.csv and write headline.md, paper_tables.md,
    paper_summary.json and (with `figures`) the figures and figures.md into `out`. Raises NoRuns
    when there is no such CSV."""
    out = pathlib.Path(out)
    data = load(out)
    rec = record(out, data)
    summary = {mode: mode_report(md, rec[mode], n_boot, seed) for mode, md in data.items()}
    _write(out / "paper_tables.md", render_tables(data, summary, rec))
    _write(out / "headline.md", render_headline(data, summary, rec))
    _write(out / "paper_summary.json", json.dumps(_jsonable(summary), indent=1, ensure_ascii=False) + "\n")
    if figures:
        _write(out / "figures.md", draw(data, summary, out, n_boot, seed))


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
