"""A run's record files, written whole or not at all and read back strictly: atomic writes (a
temporary file, then a rename) that name a full disk, the JSON form of a config dataclass and
back, and the metrics / episodes CSVs with their checks."""

from __future__ import annotations

import csv
import dataclasses
import errno
import io
import os
import pathlib
import shutil
from typing import Any, Iterable, Mapping


class DiskFull(OSError):
    """No space left on the device a run writes to (errno ENOSPC)."""


def no_space(err: BaseException | None) -> bool:
    """Whether `err`, or an error that led to it, is a full disk: ENOSPC, or orbax's (TensorStore's)
    wording of it."""
    while err is not None:
        if (isinstance(err, OSError) and err.errno == errno.ENOSPC) or "No space left on device" in str(err):
            return True
        err = err.__cause__ or err.__context__
    return False


def disk_full(directory: str | os.PathLike, needed: int | None = None) -> DiskFull:
    """The one-line DiskFull for writing `needed` bytes (None: not known) into `directory`, with the
    space free on its device (measured at the nearest folder that exists)."""
    where = pathlib.Path(directory).absolute()
    while not where.exists() and where != where.parent:
        where = where.parent
    try:
        free = shutil.disk_usage(where).free
    except OSError:
        free = None
    if needed is None:
        need = "could not be written" + ("" if free is None else f", {free:,} bytes are free")
    elif free is not None and free >= needed:  # what failed had taken space that is free again now
        need = f"needs about {needed:,} bytes, more with the writes under way then; {free:,} bytes are free now"
    else:
        need = f"needs about {needed:,} bytes" + ("" if free is None else f", {free:,} bytes are free")
    err = DiskFull(f"no space left on the device of {directory}: what it writes {need}; free some space there")
    err.errno = errno.ENOSPC
    return err


TMP_INFIX = ".tmp-"  # `.<name>.tmp-<pid>`: a file being written by `atomic_write_text`


def atomic_write_text(path: pathlib.Path, text: str) -> None:
    """Write `text` to `path` so that readers see either the old file or the whole new one; on
    failure the temporary file is removed (a full disk: DiskFull naming the folder and the bytes)."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}{TMP_INFIX}{os.getpid()}")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        if no_space(err) and not isinstance(err, DiskFull):
            raise disk_full(path.parent, len(text.encode("utf-8"))) from None
        raise


def to_jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, pathlib.Path):
        return str(obj)
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return obj


class DamagedRecord(ValueError):
    """A file of a run's record (prior.json, metrics.csv, episodes.csv) is missing or damaged."""


# --------------------------------------------------------------------------------------------
# configs: a command dataclass to config.json and back


def from_jsonable(cls, data: Any):
    """Rebuild a (nested) config dataclass from its JSON form (`to_jsonable`'s inverse) with dacite:
    lists become tuples, strings paths where a field is one. ValueError naming the field for one
    `cls` does not have or a value of the wrong kind (a plain value where `cls` has a group of
    settings: the config of another command)."""
    import dacite

    try:
        return dacite.from_dict(cls, data, config=dacite.Config(cast=[tuple, pathlib.Path], strict=True))
    except dacite.UnexpectedDataError as err:
        raise ValueError(f"saved config has an unknown field {cls.__name__}.{sorted(err.keys)[0]}") from None
    except dacite.DaciteError as err:
        raise ValueError(f"saved config: {err}") from None


# --------------------------------------------------------------------------------------------
# metrics: CSV (the record) + TensorBoard (for watching a run live)


def scalar(value: Any) -> Any:
    """A Python scalar for a CSV cell: numpy/jax 0-d arrays unwrapped; anything else must be a scalar."""
    if hasattr(value, "item") and getattr(value, "size", 1) == 1 and getattr(value, "ndim", 0) == 0:
        value = value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"metrics must be scalars or strings, got {type(value).__name__}: {value!r}")


def _parse_cell(text: str) -> Any:
    """Inverse of how csv writes a scalar: int, float (nan/inf included), bool, else the string."""
    for parse in (int, float):
        try:
            return parse(text)
        except ValueError:
            pass
    if text in ("True", "False"):
        return text == "True"
    return text


def _union_keys(rows: Iterable[Mapping[str, Any]]) -> list[str]:
    keys: dict[str, None] = {}
    for row in rows:
        keys.update(dict.fromkeys(row))
    return list(keys)


def rows_to_csv(rows: Iterable[Mapping[str, Any]]) -> str:
    """CSV text whose header is the union of the rows' keys in first-seen order; blank where missing."""
    rows = list(rows)
    buf = io.StringIO()
    if rows:
        writer = csv.DictWriter(buf, fieldnames=_union_keys(rows), restval="")
        writer.writeheader()
        writer.writerows(rows)
    return buf.getvalue()


def read_csv_rows(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Rows of a metrics CSV with numbers parsed back; blank cells are left out of the row."""
    with open(path, newline="", encoding="utf-8") as f:
        return [{k: _parse_cell(v) for k, v in row.items() if v not in ("", None)} for row in csv.DictReader(f)]


def whole_rows(path: str | os.PathLike) -> tuple[list[dict[str, Any]], int | None]:
    """(rows, cut) of a metrics CSV (`read_csv_rows`) whose last row may be cut off: where the
    file ends inside a row (no line end after it, or fewer cells than the header) that row is left
    out and `cut` is its number (from 1, the header not counted), else None. A row before the last
    with fewer cells than the header is DamagedRecord, naming it."""
    rows = read_csv_rows(path)
    if not rows:
        return rows, None
    with open(path, newline="", encoding="utf-8") as f:
        text = f.read()
    cells = [len(r) for r in csv.reader(io.StringIO(text)) if r]  # the header's, then each row's (as read_csv_rows)
    short = [n for n, count in enumerate(cells[1:], 1) if count < cells[0]]
    if short and short[0] < len(rows):
        raise DamagedRecord(f"{path} row {short[0]}: {cells[short[0]]} of the header's {cells[0]} cells")
    if short or not text.endswith("\n"):
        return rows[:-1], len(rows)
    return rows, None


def missing_only_a_line_end(path: str | os.PathLike) -> bool:
    """Whether a CSV's last row has every cell of the header but no line end after it: whole, or
    cut inside its last cell (which cannot be told apart)."""
    with open(path, newline="", encoding="utf-8") as f:
        text = f.read()
    cells = [len(r) for r in csv.reader(io.StringIO(text)) if r]
    return len(cells) > 1 and not text.endswith("\n") and cells[-1] == cells[0] and not text.endswith(",")


def read_history(path: str | os.PathLike, step_key: str = "env_steps") -> tuple[list[dict[str, Any]], int | None]:
    """(rows, cut) of a run's history (metrics.csv: one per epoch; episodes.csv: one per episode),
    checked as a resume needs them: DamagedRecord naming the file and the rows where it cannot be
    read, where a row's epoch (episode) or `step_key` is not an integer, or where the count skips
    or repeats (a row lost, or written twice). A last row the file cuts off is left out, `cut`
    being its number (`whole_rows`). Rows are counted from 1, the header not counted."""
    try:
        rows, cut = whole_rows(path)
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise DamagedRecord(f"{path} is unreadable ({type(err).__name__}: {err})") from None
    index = next((k for k in ("epoch", "episode") if rows and k in rows[0]), None)
    for n, row in enumerate(rows, 1):
        for key in (index, step_key):
            value = row.get(key) if key is not None else 0
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not float(value).is_integer():
                raise DamagedRecord(f"{path} row {n}: {key}={row.get(key, '')!r} is not a whole number")
    for n, (before, after) in enumerate(zip(rows, rows[1:]), 2):
        if index is not None and after[index] != before[index] + 1:
            what = (
                f"{index} {after[index]} twice"
                if after[index] == before[index]
                else f"{index} {before[index]} is followed by {after[index]}"
            )
            raise DamagedRecord(f"{path} rows {n - 1}-{n}: {what}; the history must hold one row per {index}")
    return rows, cut
