"""The per-seed logs: <out>/<mode>/<variant>/seed<k>.csv read into `ModeData`, and what the record
holds and lacks."""

from __future__ import annotations

import csv
import json
import math
import pathlib
import re
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from .variants import EXPECTED, LAST, MODES, order_key


class NoRuns(FileNotFoundError):
    """--out holds no <mode>/<variant>/seed<k>.csv."""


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
        variants = dict(sorted(variants.items(), key=lambda kv: order_key(kv[0])))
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
