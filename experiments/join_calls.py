"""Join a comparison that ran as one piece over several calls of a machine that kept the program's
saved state (--state) between them but not its --out folder, so that each call wrote only the
epochs it ran (experiments/paper.py continues the CSVs it finds; these calls found none).

  python experiments/join_calls.py OUT PART [PART ...]

Each PART is one call's --out, in the order they ran. Every CSV (<mode>/<variant>/seed<k>.csv) is
the calls' rows one after another, checked: the same header in every call, epochs 1, 2, ... with
none missing or repeated. setup-*.json are the first call's (checked equal in every call but the
commit and device); timing.json joins the calls' records as one piece's calls. Then the report.
"""

from __future__ import annotations

import csv
import json
import pathlib
import sys

EXPERIMENTS = pathlib.Path(__file__).resolve().parent


def join_csv(parts: list[pathlib.Path]) -> list[list[str]]:
    header, rows = None, []
    for part in parts:
        if not part.is_file():
            continue
        table = list(csv.reader(part.open(newline="")))
        if header is not None and table[0] != header:
            raise SystemExit(f"error: {part}: its columns differ from the earlier calls'")
        header = table[0]
        rows += table[1:]
    epochs = [int(float(r[header.index("epoch")])) for r in rows]
    if epochs != list(range(1, len(epochs) + 1)):
        raise SystemExit(f"error: {parts[-1]}: the calls' epochs {epochs} are not 1, 2, ... in order")
    return [header] + rows


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 3:
        raise SystemExit(__doc__)
    out, parts = pathlib.Path(argv[0]), [pathlib.Path(p) for p in argv[1:]]
    sys.path.insert(0, str(EXPERIMENTS))
    import paper

    names = sorted({p.relative_to(part) for part in parts for p in part.glob("*/*/seed*.csv")})
    for name in names:
        joined = join_csv([part / name for part in parts])
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        with (out / name).open("w", newline="") as f:
            csv.writer(f).writerows(joined)
    for setup in sorted({p.relative_to(part) for part in parts for p in part.glob("*/setup-*.json")}):
        records = [json.loads((part / setup).read_text()) for part in parts if (part / setup).is_file()]
        same = [{k: v for k, v in r.items() if k not in ("commit", "device")} for r in records]
        if any(s != same[0] for s in same):
            raise SystemExit(f"error: {setup}: the calls ran different setups")
        (out / setup).write_text(json.dumps(records[0], indent=2) + "\n")
    timing = out / "timing.json"
    timing.unlink(missing_ok=True)
    for part in parts:
        for piece in json.loads((part / "timing.json").read_text())["pieces"]:
            for call in piece.get("calls", [piece]):
                record = paper.record_piece(timing, call, json.loads((part / "timing.json").read_text())["epochs"])
                timing.write_text(json.dumps(record, indent=2) + "\n")
    print(f"joined {len(names)} CSVs of {len(parts)} calls into {out}")
    paper.report(out)


if __name__ == "__main__":
    main()
