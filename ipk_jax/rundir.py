"""The run directory: config, metrics and prior written atomically (write a temporary file, then rename)."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import datetime as _dt
import io
import json
import os
import pathlib
import re
import shutil
from typing import Any, Iterable, Mapping

import numpy as np

from ipk_jax.records import TMP_INFIX, DamagedRecord, DiskFull, atomic_write_text, disk_full, no_space, to_jsonable

CHECKPOINTS = "checkpoints"  # the folder of a run's checkpoints
PRIOR = "prior.json"  # the calibrated prior: {"table": 4x2 motor image directions, "response": ...}
LOCK_FILE = ".lock"
# What a run writes into its directory; `--run.overwrite` removes these (and nothing else).
RUN_ARTEFACTS = (
    "config.json",
    "prior.json",
    "detector.json",
    "metrics.csv",
    "episodes.csv",
    "returns.png",
    "tb",
    "checkpoints",
)


class RunDirBusy(ValueError):
    """Another process holds the run directory's lock."""


class RunDirNotEmpty(ValueError):
    """A fresh run was pointed at a directory that already holds files."""


def _same_file(fd: int, path: pathlib.Path) -> bool:
    """Whether the open file `fd` is still the one at `path` (not removed or replaced since)."""
    try:
        return os.path.samestat(os.fstat(fd), os.stat(path))
    except FileNotFoundError:
        return False


def safe_name(name: str) -> str:
    """`name` as one path component: anything but letters, digits and ._+=- becomes '_', leading
    and trailing dots and underscores go (so '..' or 'a/../../b' cannot leave the root)."""
    clean = re.sub(r"[^A-Za-z0-9._+=-]+", "_", str(name)).strip("._")
    return clean or "run"


class RunDir:
    """One run's output folder.

    `lock()` makes this process its one writer: an exclusive `flock` on `<dir>/.lock` (which
    names the holder), held until `unlock()`, until this object is garbage-collected, or until
    the process ends (the kernel drops it then, so a killed run leaves no lock held). The first
    two, and an exit of the interpreter, remove the file as well: only a killed run leaves it,
    naming a process that is gone, and the next run takes it over."""

    def __init__(self, path: str | os.PathLike):
        self.path = pathlib.Path(path)
        self.made = not self.path.exists()  # by this object: `unlock` removes it again if it is left empty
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
            run = cls(path)
            run.made = True
            return run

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

        lock_file = self.path / LOCK_FILE
        while True:
            fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = os.pread(fd, 4096, 0).decode("utf-8", errors="replace").strip() or "a process"
                os.close(fd)
                raise RunDirBusy(
                    f"run directory {self.path} is in use: {holder} holds {lock_file}; "
                    f"wait for it to finish (or stop it), or choose another --run.dir"
                ) from None
            if _same_file(fd, lock_file):
                break
            os.close(fd)  # its holder removed that file as it unlocked (`_remove_if_unused`): lock the new one
        stamp = _dt.datetime.now().isoformat(timespec="seconds")
        holder = f"pid {os.getpid()} on {socket.gethostname()} since {stamp}\n".encode()
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, holder, 0)
            os.fsync(fd)
        except OSError as err:
            self._remove_if_unused()  # no empty `.lock` (nor the directory made for it) left behind
            os.close(fd)
            if no_space(err):
                raise disk_full(self.path, len(holder)) from None
            raise
        self._lock_fd = fd
        self._finalizer = weakref.finalize(self, _release, lock_file, fd)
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
            print(
                f"note: removed what an interrupted run left half-written in {self.path}: {', '.join(sorted(gone))}",
                file=sys.stderr,
                flush=True,
            )
        return gone

    def _remove_if_unused(self) -> None:
        """While the lock is held: where the directory holds nothing but its lock file (a run
        stopped before it wrote anything), remove that file, and the directory if this object
        made it."""
        if self.contents():
            return
        (self.path / LOCK_FILE).unlink(missing_ok=True)
        if self.made:
            with contextlib.suppress(OSError):  # another file came meanwhile: kept
                self.path.rmdir()

    def unlock(self) -> None:
        """Release the lock and remove its file (`_release`); a directory left holding nothing
        else goes with it (`_remove_if_unused`)."""
        if self._finalizer is not None:
            self._remove_if_unused()
            self._finalizer()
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

    def record_prior(self, prior: "Prior") -> None:
        """prior.json of `prior`: its calibration with its source, or a copy of the file it was
        read from; nothing for a run's own prior.json (read back on resume)."""
        own = self.path / PRIOR
        if prior.calibration is not None:
            c = prior.calibration
            self.write_json(PRIOR, {"table": c.table, "response": c.response, **prior.source})
        elif prior.path is not None and prior.path.resolve() != own.resolve():
            atomic_write_text(own, prior.path.read_text(encoding="utf-8"))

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
        raise DamagedRecord(f'{path} holds no "table" (a prior.json is {{"table": {motors}x2 motor image directions}})')
    try:
        table = np.asarray(data["table"], np.float32)
    except (TypeError, ValueError) as err:
        raise DamagedRecord(f"{path}: the prior table is not numbers ({err})") from None
    if table.shape != (motors, 2) or not np.all(np.isfinite(table)):
        raise DamagedRecord(
            f"{path}: the prior table must be {motors}x2 finite numbers, got "
            f"{table.tolist() if table.size <= 2 * motors else f'shape {table.shape}'}"
        )
    return table


@dataclasses.dataclass(frozen=True)
class Prior:
    """A run's prior table and where it came from: `calibration` measured for this run (recorded
    in prior.json with `source`), or `path`, a prior.json read (copied into the run); neither for
    the run's own prior.json read back on resume."""

    table: np.ndarray
    calibration: Any = None
    path: pathlib.Path | None = None
    source: Mapping[str, Any] = dataclasses.field(default_factory=dict)


def find_prior(
    prior, calibrate, resume: str | os.PathLike | None = None, init_from=None, progress: bool = True, **source
) -> Prior:
    """The prior a run acts on, found and measured but not recorded (`RunDir.record_prior` does):
    on resume the run's own prior.json, else `prior.table` or `init_from`'s run where it has one,
    else measured by `calibrate()` (a `ipk_jax.priors.Calibration`)."""
    theirs = pathlib.Path(init_from) / PRIOR if init_from else None
    given = prior.table or (theirs if theirs is not None and theirs.exists() else None)  # a sac run may have none
    if resume is not None:  # the prior it learned with, never another one: a missing or damaged file stops the run
        try:
            return Prior(read_prior(pathlib.Path(resume) / PRIOR))
        except DamagedRecord as err:
            raise DamagedRecord(
                f"{err}; a resumed run acts on the prior it learned with, so it is not "
                f"calibrated again: put the file back, or start a new run"
            ) from None
    if given is not None:
        return Prior(read_prior(given), path=pathlib.Path(given))
    import time

    if progress:
        print("calibrating the prior (MuJoCo C, a few seconds)...", flush=True)
    t0 = time.perf_counter()
    calibration = calibrate()
    if progress:
        print(
            f"calibrated the prior in {time.perf_counter() - t0:.1f} s (motor image directions, w l):\n"
            f"{calibration.table}",
            flush=True,
        )
    return Prior(np.asarray(calibration.table, np.float32), calibration, source=source)


def _release(lock_file: pathlib.Path, fd: int) -> None:
    """Remove the lock file held through `fd`, then close `fd` (which releases the lock). A process
    waiting on the removed file finds it gone once it has the lock, and locks a new one (`RunDir.lock`)."""
    with contextlib.suppress(OSError):
        if _same_file(fd, lock_file):
            lock_file.unlink()
    os.close(fd)


def open_run_dir(
    root: pathlib.Path, explicit: pathlib.Path | None, resume: pathlib.Path | None, name: str, overwrite: bool = False
) -> RunDir:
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

        go_on = (
            f"continue that run with --resume {run.path}, or pass --run.overwrite to replace it"
            if checkpoint.all_steps(run.path / CHECKPOINTS)
            else "it holds no checkpoint, so there is "
            "nothing to resume: pass --run.overwrite to replace it, or choose another --run.dir"
        )
        raise RunDirNotEmpty(f"--run.dir {run.path} is not empty ({shown}); {go_on}")
    if held:
        run.clear_run()
    return run


# What every message about a run directory without a checkpoint advises, whichever way it was met.
NO_CHECKPOINT = (
    "no checkpoint in that run directory (it stopped before its first was saved), so there is "
    "nothing to resume: start a new run, into it with --run.overwrite or into another --run.dir"
)


def command_run_dir(cmd, name: str) -> RunDir:
    """`open_run_dir` for a command `cmd` (its run.root, run.dir, run.overwrite and resume)."""
    return open_run_dir(cmd.run.root, cmd.run.dir, getattr(cmd, "resume", None), name, overwrite=cmd.run.overwrite)


def opened_run_dir(cmd, name: str) -> RunDir:
    """`command_run_dir`, a directory that is busy, (for a fresh run) not empty, or on a full disk
    raising `ipk_jax.exits.UserError` with the reason."""
    from ipk_jax.exits import UserError

    try:
        return command_run_dir(cmd, name)
    except (ValueError, DiskFull) as err:
        raise UserError(str(err)) from None
