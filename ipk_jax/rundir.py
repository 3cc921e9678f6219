"""The run directory: config, metrics and prior written atomically (write a temporary file, then rename)."""
from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import io
import json
import os
import pathlib
from typing import Any, Iterable, Mapping


def atomic_write_text(path: pathlib.Path, text: str) -> None:
    """Write `text` to `path` so that readers see either the old file or the whole new one."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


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


class RunDir:
    """One run's output folder."""

    def __init__(self, path: str | os.PathLike):
        self.path = pathlib.Path(path)
        self.path.mkdir(parents=True, exist_ok=True)

    @classmethod
    def create(cls, root: str | os.PathLike, name: str) -> "RunDir":
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        path = pathlib.Path(root) / f"{name}-{stamp}"
        suffix = 1
        while path.exists():
            suffix += 1
            path = pathlib.Path(root) / f"{name}-{stamp}-{suffix}"
        return cls(path)

    def write_json(self, name: str, obj: Any) -> pathlib.Path:
        target = self.path / name
        atomic_write_text(target, json.dumps(to_jsonable(obj), indent=2) + "\n")
        return target

    def write_csv(self, name: str, rows: Iterable[Mapping[str, Any]]) -> pathlib.Path:
        rows = list(rows)
        buf = io.StringIO()
        if rows:
            writer = csv.DictWriter(buf, fieldnames=list(rows[0].keys()))
            writer.writeheader()
            writer.writerows(rows)
        target = self.path / name
        atomic_write_text(target, buf.getvalue())
        return target
