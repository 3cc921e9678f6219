"""The run directory: config, metrics and prior written atomically (write a temporary file, then rename)."""
from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import errno
import io
import json
import os
import pathlib
import re
import shutil
from typing import Any, Iterable, Mapping

import numpy as np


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
    """The one-line DiskFull for writing `needed` bytes (None: not known) into `directory`."""
    try:
        free = f"{shutil.disk_usage(directory).free:,} bytes are free"
    except OSError:
        free = "the free space is unknown"
    need = f"needs about {needed:,} bytes" if needed is not None else "could not be written"
    err = DiskFull(f"no space left on the device of {directory}: what it writes {need}, {free}; "
                   f"free some space there")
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


CHECKPOINTS = "checkpoints"  # the folder of a run's checkpoints
PRIOR = "prior.json"  # the calibrated prior: {"table": 4x2 motor image directions, "response": ...}
LOCK_FILE = ".lock"
# What a run writes into its directory; `--run.overwrite` removes these (and nothing else).
RUN_ARTEFACTS = ("config.json", "prior.json", "detector.json", "metrics.csv", "episodes.csv",
                 "returns.png", "tb", "checkpoints")


class RunDirBusy(ValueError):
    """Another process holds the run directory's lock."""


class RunDirNotEmpty(ValueError):
    """A fresh run was pointed at a directory that already holds files."""


def safe_name(name: str) -> str:
    """`name` as one path component: anything but letters, digits and ._+=- becomes '_', leading
    and trailing dots and underscores go (so '..' or 'a/../../b' cannot leave the root)."""
    clean = re.sub(r"[^A-Za-z0-9._+=-]+", "_", str(name)).strip("._")
    return clean or "run"


class RunDir:
    """One run's output folder.

    `lock()` makes this process its one writer: an exclusive `flock` on `<dir>/.lock` (which
    names the holder), held until `unlock()`, until this object is garbage-collected, or until
    the process ends (the kernel drops it then, so a crashed run leaves no stale lock)."""

    def __init__(self, path: str | os.PathLike):
        self.path = pathlib.Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock_fd: int | None = None
        self._finalizer = None

    @classmethod
    def create(cls, root: str | os.PathLike, name: str) -> "RunDir":
        """A new directory `<root>/<name>-<timestamp>[-n]` (name made safe; never an existing one)."""
        root = pathlib.Path(root)
        stem = f"{safe_name(name)}-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}"
        root.mkdir(parents=True, exist_ok=True)
        suffix = 1
        while True:
            path = root / (stem if suffix == 1 else f"{stem}-{suffix}")
            if path.resolve().parent != root.resolve():  # safe_name makes this impossible; be sure
                raise ValueError(f"run directory name {name!r} would leave {root}")
            try:
                path.mkdir()  # atomic: two processes starting at once get different directories
            except FileExistsError:
                suffix += 1
                continue
            return cls(path)

    # ---------------------------------------------------------------------------- ownership

    @property
    def locked(self) -> bool:
        return self._lock_fd is not None

    def lock(self) -> "RunDir":
        """Become the directory's one writer, or raise RunDirBusy naming the process that is."""
        if self._lock_fd is not None:
            return self
        import fcntl
        import socket
        import weakref

        fd = os.open(self.path / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 4096, 0).decode("utf-8", errors="replace").strip() or "a process"
            os.close(fd)
            raise RunDirBusy(
                f"run directory {self.path} is in use: {holder} holds {self.path / LOCK_FILE}; "
                f"wait for it to finish (or stop it), or choose another --run.dir"
            ) from None
        stamp = _dt.datetime.now().isoformat(timespec="seconds")
        holder = f"pid {os.getpid()} on {socket.gethostname()} since {stamp}\n".encode()
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, holder, 0)
            os.fsync(fd)
        except OSError as err:
            os.close(fd)
            if no_space(err):
                raise disk_full(self.path, len(holder)) from None
            raise
        self._lock_fd = fd
        self._finalizer = weakref.finalize(self, os.close, fd)
        self.remove_leftovers()
        return self

    def remove_leftovers(self) -> list[str]:
        """Remove what a killed process left half-written: `.<name>.tmp-<pid>` files, and in
        checkpoints/ its unfinished saves and half-pruned steps (`ipk_jax.checkpoint.remove_leftovers`).
        Only with the lock: no other writer can be at work. Says on stderr what went; returns it."""
        import sys

        gone = []
        for child in self.path.iterdir():
            if child.name.startswith(".") and TMP_INFIX in child.name and child.is_file():
                child.unlink(missing_ok=True)
                gone.append(child.name)
        if (self.path / CHECKPOINTS).is_dir():
            from ipk_jax import checkpoint

            gone += [f"{CHECKPOINTS}/{name}" for name in checkpoint.remove_leftovers(self.path / CHECKPOINTS)]
        if gone:
            print(f"note: removed what an interrupted run left half-written in {self.path}: {', '.join(sorted(gone))}",
                  file=sys.stderr, flush=True)
        return gone

    def unlock(self) -> None:
        if self._finalizer is not None:
            self._finalizer()  # closes the descriptor, which releases the lock
        self._lock_fd = self._finalizer = None

    def __enter__(self) -> "RunDir":
        return self.lock()

    def __exit__(self, *exc) -> None:
        self.unlock()

    def contents(self) -> list[str]:
        """Names in the directory other than the lock file."""
        return sorted(p.name for p in self.path.iterdir() if p.name != LOCK_FILE)

    def clear_run(self) -> None:
        """Remove what an earlier run wrote (RUN_ARTEFACTS); other files are left. Needs the lock."""
        if not self.locked:
            raise RuntimeError(f"clearing {self.path} needs its lock")
        for name in RUN_ARTEFACTS:
            target = self.path / name
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)
            elif target.exists() or target.is_symlink():
                target.unlink()

    def write_json(self, name: str, obj: Any) -> pathlib.Path:
        target = self.path / name
        atomic_write_text(target, json.dumps(to_jsonable(obj), indent=2) + "\n")
        return target

    def write_prior(self, calibration, **extra) -> pathlib.Path:
        """prior.json from a `ipk_jax.priors.Calibration` (and `extra` fields, e.g. its source)."""
        return self.write_json(PRIOR, {"table": calibration.table, "response": calibration.response, **extra})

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


class DamagedRecord(ValueError):
    """A file of a run's record (prior.json, metrics.csv, episodes.csv) is missing or damaged."""


def read_prior(path: str | os.PathLike, motors: int = 4) -> np.ndarray:
    """The table of a prior.json (one row per motor, its image direction in w and l); DamagedRecord
    naming the file where it is missing, not JSON, or holds no finite motors x 2 "table"."""
    try:
        data = json.loads(pathlib.Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DamagedRecord(f"{path} is missing") from None
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise DamagedRecord(f"{path} is unreadable ({type(err).__name__}: {err})") from None
    if not isinstance(data, dict) or "table" not in data:
        raise DamagedRecord(f"{path} holds no \"table\" (a prior.json is {{\"table\": {motors}x2 motor image directions}})")
    try:
        table = np.asarray(data["table"], np.float32)
    except (TypeError, ValueError) as err:
        raise DamagedRecord(f"{path}: the prior table is not numbers ({err})") from None
    if table.shape != (motors, 2) or not np.all(np.isfinite(table)):
        raise DamagedRecord(f"{path}: the prior table must be {motors}x2 finite numbers, got "
                            f"{table.tolist() if table.size <= 2 * motors else f'shape {table.shape}'}")
    return table


def prior_table(run: RunDir, prior, calibrate, resume: bool = False, init_from=None, progress: bool = True,
                **source) -> tuple[np.ndarray, Any]:
    """The run's prior table and its `Calibration` (None where none ran): read back from the run's
    own prior.json on resume, else read from `prior.table` or `init_from`'s run where it has one (and
    copied into the run), else measured by `calibrate()` and written to prior.json with `source`."""
    own = run.path / PRIOR
    theirs = pathlib.Path(init_from) / PRIOR if init_from else None
    given = prior.table or (theirs if theirs is not None and theirs.exists() else None)  # a sac run may have none
    if resume:  # the prior it learned with, never another one: a missing or damaged file stops the run
        try:
            return read_prior(own), None
        except DamagedRecord as err:
            raise DamagedRecord(f"{err}; a resumed run acts on the prior it learned with, so it is not "
                                f"calibrated again: put the file back, or start a new run") from None
    if given is not None:
        table = read_prior(given)
        if pathlib.Path(given).resolve() != own.resolve():
            shutil.copyfile(given, own)
        return table, None
    import time

    if progress:
        print("calibrating the prior (MuJoCo C, a few seconds)...", flush=True)
    t0 = time.perf_counter()
    calibration = calibrate()
    run.write_prior(calibration, **source)
    if progress:
        print(f"calibrated the prior in {time.perf_counter() - t0:.1f} s (motor image directions, w l):\n"
              f"{calibration.table}", flush=True)
    return np.asarray(calibration.table, np.float32), calibration


def open_run_dir(root: pathlib.Path, explicit: pathlib.Path | None, resume: pathlib.Path | None, name: str,
                 overwrite: bool = False) -> RunDir:
    """The run directory, locked by this process (`RunDir.lock`) before anything is written.

    resume: that directory, which must hold checkpoints. explicit (--run.dir): used if empty;
    one that already holds files is refused (a fresh run would mix its lineage with the old
    one's), unless `overwrite`, which removes the earlier run's files first. Otherwise a new
    `<root>/<name>-<timestamp>` (name made safe, so it stays under root). Raises ValueError
    (RunDirBusy, RunDirNotEmpty) with the reason."""
    if resume is not None:
        if not (pathlib.Path(resume) / CHECKPOINTS).exists():
            raise ValueError(f"--resume {resume}: {NO_CHECKPOINT}")
        return RunDir(resume).lock()
    if not explicit:
        return RunDir.create(root, name).lock()
    run = RunDir(explicit).lock()
    held = run.contents()
    if held and not overwrite:
        run.unlock()
        shown = ", ".join(held[:6]) + (", ..." if len(held) > 6 else "")
        from ipk_jax import checkpoint

        go_on = (f"continue that run with --resume {run.path}, or pass --run.overwrite to replace it"
                 if checkpoint.all_steps(run.path / CHECKPOINTS) else f"it holds no checkpoint, so there is "
                 f"nothing to resume: pass --run.overwrite to replace it, or choose another --run.dir")
        raise RunDirNotEmpty(f"--run.dir {run.path} is not empty ({shown}); {go_on}")
    if held:
        run.clear_run()
    return run


# What every message about a run directory without a checkpoint advises, whichever way it was met.
NO_CHECKPOINT = ("no checkpoint in that run directory (it stopped before its first was saved), so there is "
                 "nothing to resume: start a new run, into it with --run.overwrite or into another --run.dir")


def command_run_dir(cmd, name: str) -> RunDir:
    """`open_run_dir` for a command `cmd` (its run.root, run.dir, run.overwrite and resume)."""
    return open_run_dir(cmd.run.root, cmd.run.dir, getattr(cmd, "resume", None), name, overwrite=cmd.run.overwrite)


def opened_run_dir(cmd, name: str) -> RunDir:
    """`command_run_dir` for a command line: a directory that is busy or (for a fresh run) not
    empty stops the program with exit code 2 and the reason."""
    import sys

    try:
        return command_run_dir(cmd, name)
    except (ValueError, DiskFull) as err:
        print(f"error: {err}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None


# --------------------------------------------------------------------------------------------
# configs: a command dataclass to config.json and back


def from_jsonable(cls, data: Any):
    """Rebuild a (nested) config dataclass from its JSON form (`to_jsonable`'s inverse); ValueError
    for a field `cls` does not have, or a plain value where `cls` has a nested config (the config
    of another command)."""
    if dataclasses.is_dataclass(cls) and isinstance(data, dict):
        hints = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {}
        for name, value in data.items():
            if name not in hints:
                raise ValueError(f"saved config has an unknown field {cls.__name__}.{name}")
            default = getattr(cls(), name)
            field_cls = type(default) if dataclasses.is_dataclass(default) else None
            if field_cls is not None:
                if not isinstance(value, dict):
                    raise ValueError(f"saved config has {value!r} for {cls.__name__}.{name}, a group of settings")
                kwargs[name] = from_jsonable(field_cls, value)
            elif isinstance(value, list):
                kwargs[name] = tuple(value)
            elif isinstance(default, pathlib.Path) or (name in ("root", "dir", "resume", "table", "init_from")
                                                       and value is not None):
                kwargs[name] = pathlib.Path(value)
            else:
                kwargs[name] = value
        return cls(**kwargs)
    return data


# --------------------------------------------------------------------------------------------
# metrics: CSV (the record) + TensorBoard (for watching a run live)


def _scalar(value: Any) -> Any:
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


def read_history(path: str | os.PathLike, step_key: str = "env_steps") -> list[dict[str, Any]]:
    """The rows of a run's history (metrics.csv: one per epoch; episodes.csv: one per episode),
    checked as a resume needs them: DamagedRecord naming the file and the rows where it cannot be
    read, where a row's epoch (episode) or `step_key` is not an integer, or where the count skips
    or repeats (a row lost, or written twice). Rows are counted from 1, the header not counted."""
    try:
        rows = read_csv_rows(path)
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
            what = (f"{index} {after[index]} twice" if after[index] == before[index] else
                    f"{index} {before[index]} is followed by {after[index]}")
            raise DamagedRecord(f"{path} rows {n - 1}-{n}: {what}; the history must hold one row per {index}")
    return rows


def _dir_of(run_dir: "RunDir | str | os.PathLike") -> pathlib.Path:
    return pathlib.Path(run_dir.path if isinstance(run_dir, RunDir) else run_dir)


# TensorBoard groups: a metric's tag is <group>/<name>, the group's prefix dropped from the name
# (eval_actor_return -> eval/actor_return, critic_loss -> sac/critic_loss). The CSV keeps the keys.
TB_PREFIXES = {"eval_": "eval", "train_": "train", "model_": "model"}
TB_GROUPS = {
    "sac": ("critic_loss", "actor_loss", "alpha_loss", "alpha", "q_mean", "entropy", "update_steps"),
    "model": ("rollout_length", "mbpo_share", "elites"),
    "ipk": ("kl", "zeta_bas", "zeta_bas_end", "penalty", "mu_hat", "sigma2_hat"),
}


def tb_tag(key: str) -> str:
    """The TensorBoard tag of a metric key: eval/, train/, sac/, model/ or ipk/ (train/ for any
    other per-epoch figure: episodes, speed, ...)."""
    for prefix, group in TB_PREFIXES.items():
        if key.startswith(prefix):
            return f"{group}/{key[len(prefix):]}"
    for group, keys in TB_GROUPS.items():
        if key in keys:
            return f"{group}/{key}"
    return f"train/{key}"


def flat_settings(config: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A saved config's settings as dotted names and TensorBoard-friendly values (numbers,
    strings, bools; anything else as its text)."""
    out: dict[str, Any] = {}
    for name, value in config.items():
        if isinstance(value, Mapping):
            out.update(flat_settings(value, f"{prefix}{name}."))
        else:
            out[prefix + name] = value if isinstance(value, (bool, int, float, str)) else str(value)
    return out


class MetricsLogger:
    """Per-epoch scalar metrics: `<run_dir>/<name>.csv`, rewritten atomically on every `log`, and
    TensorBoard events under `<run_dir>/tb/<name>/`, flushed on every `log` (tags grouped, see
    `tb_tag`; NaN/Inf left out; the settings of `<run_dir>/config.json` as hyperparameters).

    The CSV is the record (plots and comparisons read it); rows may gain keys over time. With
    `resume=True` the existing CSV is read back so the resumed run continues the same file; pass
    `resume_step` (the checkpoint's value of `step_key`) to drop rows logged after that checkpoint,
    which TensorBoard is told to discard as well (`purge_step`), so a resumed curve has no duplicates.
    """

    def __init__(
        self,
        run_dir: "RunDir | str | os.PathLike",
        name: str = "metrics",
        *,
        step_key: str = "env_steps",
        resume: bool = False,
        resume_step: int | None = None,
        tensorboard: bool = True,
        wandb: bool = False,
    ):
        self.dir = _dir_of(run_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.name = name
        self.step_key = step_key
        self.csv_path = self.dir / f"{name}.csv"
        self.rows: list[dict[str, Any]] = []
        if resume and self.csv_path.exists():
            self.rows = read_csv_rows(self.csv_path)
            if resume_step is not None:
                self.rows = [r for r in self.rows if not (step_key in r and r[step_key] > resume_step)]
                atomic_write_text(self.csv_path, rows_to_csv(self.rows))
        self.tb_dir = self.dir / "tb" / name
        self._writer = None
        if tensorboard:
            from tensorboardX import SummaryWriter  # only loaded when a logger is made

            purge = resume_step + 1 if (resume and resume_step is not None) else None
            self._writer = SummaryWriter(logdir=str(self.tb_dir), purge_step=purge, flush_secs=10**6)
            if not resume:  # a resumed run wrote them when it started
                self._log_hparams()
        self._wandb = self._start_wandb() if wandb else None

    def log(self, row: Mapping[str, Any]) -> dict[str, Any]:
        """Append one row (scalars / strings), rewrite the CSV and send the numbers to TensorBoard.
        The TensorBoard step is row[step_key], or the row's index when the row lacks it."""
        clean = {str(k): _scalar(v) for k, v in row.items()}
        clean = {k: v for k, v in clean.items() if v is not None}
        self.rows.append(clean)
        atomic_write_text(self.csv_path, rows_to_csv(self.rows))
        if self._writer is not None:
            step = clean.get(self.step_key, len(self.rows) - 1)
            for key, value in clean.items():
                # A value not defined yet (a loss before learning starts: NaN) is left out, not drawn.
                if key != self.step_key and isinstance(value, (bool, int, float)) and np.isfinite(value):
                    self._writer.add_scalar(tb_tag(key), float(value), global_step=int(step))
            self._writer.flush()
        if self._wandb is not None:  # the same grouped tags; a value not defined yet is left out
            step = clean.get(self.step_key, len(self.rows) - 1)
            self._wandb.log({tb_tag(k): float(v) for k, v in clean.items() if k != self.step_key
                             and isinstance(v, (bool, int, float)) and np.isfinite(v)}, step=int(step))
        return clean

    def _settings(self) -> dict:
        config = self.dir / "config.json"
        return flat_settings(json.loads(config.read_text())) if config.is_file() else {}

    def _start_wandb(self):
        """A W&B run for this run directory (its id from the directory, so a resumed run continues
        it), with the run's settings as its config."""
        import hashlib

        import wandb

        run_id = hashlib.sha256(str(self.dir.resolve()).encode()).hexdigest()[:16] + (
            "" if self.name == "metrics" else f"-{self.name}")
        return wandb.init(project="ipk-jax", name=self.dir.name, id=run_id, resume="allow", dir=str(self.dir),
                          config=self._settings())

    def _log_hparams(self) -> None:
        """The run's settings (its config.json, flattened) as TensorBoard hyperparameters and as a
        text table, so runs can be told apart and filtered in TensorBoard."""
        settings = self._settings()
        if not settings:
            return
        from tensorboardX.summary import hparams

        for summary in hparams(settings, {"eval/return": 0.0}):
            self._writer.file_writer.add_summary(summary)
        table = "| setting | value |\n|---|---|\n" + "".join(f"| {k} | {v} |\n" for k, v in settings.items())
        self._writer.add_text("hparams", table, global_step=0)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._wandb is not None:
            self._wandb.finish()
            self._wandb = None

    def __enter__(self) -> "MetricsLogger":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# plots (Agg through matplotlib.figure.Figure: no pyplot global state, no display needed)


def _save_figure(fig: Any, png_path: str | os.PathLike, dpi: int = 110) -> pathlib.Path:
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
    return _save_figure(fig, png_path)


def mean_spread(csv_paths: Iterable[str | os.PathLike], x: str, y: str) -> dict[str, Any]:
    """Mean, std, min and max of `y` over runs, on the union of their `x` values within the range all
    runs cover (runs are linearly interpolated onto it). Why: seeds of one config log at the same x
    except when a run stopped early; the common range keeps every point a mean over all runs."""
    grid, vals = aligned_runs(csv_paths, x, y)
    if not len(vals):
        return {**{k: np.zeros(0) for k in ("x", "mean", "std", "min", "max")}, "n": 0}
    return {"x": grid, "mean": vals.mean(0), "std": vals.std(0), "min": vals.min(0),
            "max": vals.max(0), "n": len(vals)}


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


# Two-sided 95% Student t quantiles by degrees of freedom (n - 1 runs), for the mean's band.
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228,
       15: 2.131, 20: 2.086, 30: 2.042}
BANDS = ("minmax", "std", "ci95")


def t95(dof: int) -> float:
    """The 95% t quantile for `dof` degrees of freedom (the nearest tabulated one at or below)."""
    return T95[max(k for k in T95 if k <= max(dof, 1))] if dof <= 30 else 1.96


def band_of(s: Mapping[str, Any], band: str):
    """The (low, high) band of a `mean_spread` result: min-max, mean ± std, or the mean's 95%
    confidence interval (mean ± t·std/√(n−1), std being the population std over the n runs)."""
    if band == "minmax":
        return s["min"], s["max"]
    if band == "std":
        return s["mean"] - s["std"], s["mean"] + s["std"]
    n = s["n"]
    half = t95(n - 1) * s["std"] / np.sqrt(max(n - 1, 1))
    return s["mean"] - half, s["mean"] + half


def plot_mean_spread(
    runs: Mapping[str, Iterable[str | os.PathLike]],
    png_path: str | os.PathLike,
    x: str = "env_steps",
    y: str = "eval_return",
    band: str = "minmax",
    title: str | None = None,
    show_runs: bool = False,
) -> pathlib.Path:
    """Compare labels (configs / algorithms), each with several runs (seeds): a mean line per label
    with a shaded band, min-max (`band="minmax"`), mean ± std (`"std"`) or the mean's 95% confidence
    interval (`"ci95"`); `show_runs` also draws every run's raw curve, thin."""
    from matplotlib.figure import Figure

    if band not in BANDS:
        raise ValueError(f"band must be one of {list(BANDS)}, got {band!r}")
    fig = Figure(figsize=(6.4, 4.0))
    ax = fig.subplots()
    for label, paths in runs.items():
        paths = list(paths)
        s = mean_spread(paths, x, y)
        if not s["n"]:
            continue
        (line,) = ax.plot(s["x"], s["mean"], label=f"{label} (n={s['n']})")
        lo, hi = band_of(s, band)
        ax.fill_between(s["x"], lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
        if show_runs:
            for path in paths:
                xs, ys = _series(read_csv_rows(path), x, y)
                ax.plot(xs, ys, color=line.get_color(), alpha=0.35, linewidth=0.6)
    if ax.lines:
        ax.legend(fontsize="small")
    else:
        ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel(x)
    ax.set_ylabel(y + {"minmax": " (mean, min-max)", "std": " (mean ± std)", "ci95": " (mean, 95% CI)"}[band])
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    return _save_figure(fig, png_path)
