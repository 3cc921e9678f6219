"""Whether two folders of `benchmarks/same_records.sh` hold the same records: every CSV row (the
wall-clock columns aside), prior.json and config.json (its run.dir and resume paths aside).

    benchmarks/same_records.sh OLD_CHECKOUT /tmp/before && benchmarks/same_records.sh . /tmp/after
    python benchmarks/same_records.py /tmp/before /tmp/after
"""

from __future__ import annotations

import csv
import json
import pathlib
import sys

CLOCK = {"steps_per_s", "epoch_seconds"}


def rows(path: pathlib.Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in CLOCK} for r in csv.DictReader(f)]


def config(path: pathlib.Path) -> dict:
    data = json.loads(path.read_text())
    data.pop("resume", None)  # where the run was, like run.dir
    for section in (data, data.get("sim", {})):  # a sweep's config holds its run config under "sim"
        section.get("run", {}).pop("dir", None)
    return data


def main(before: str, after: str) -> int:
    old, new = pathlib.Path(before), pathlib.Path(after)
    differ = 0
    files = sorted(old.rglob("*.csv")) + sorted(old.rglob("prior.json")) + sorted(old.rglob("config.json"))
    for path in files:
        other = new / path.relative_to(old)
        read = (
            rows
            if path.suffix == ".csv"
            else config
            if path.name == "config.json"
            else lambda p: json.loads(p.read_text())
        )
        same = other.exists() and read(path) == read(other)
        differ += not same
        print("same " if same else "DIFF ", path.relative_to(old))
    print(f"{len(files)} files, {differ} differ")
    return 1 if differ or not files else 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
