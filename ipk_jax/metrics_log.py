"""A run's per-epoch (per-episode) metrics: the CSV record, TensorBoard events and W&B."""

from __future__ import annotations

import json
import math
import os
import pathlib
import sys
from typing import Any, Mapping

import numpy as np

from ipk_jax.records import atomic_write_text, rows_to_csv, scalar, whole_rows
from ipk_jax.rundir import RunDir


def note(text: str) -> None:
    print(f"note: {text}", file=sys.stderr, flush=True)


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
            return f"{group}/{key[len(prefix) :]}"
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
            self.rows, cut = whole_rows(self.csv_path)
            if cut is not None:
                note(f"{self.csv_path} row {cut} is cut off (the file ends inside it); dropped")
            if resume_step is not None:
                past = [n for n, r in enumerate(self.rows, 1) if r.get(step_key, -math.inf) > resume_step]
                if past:  # an epoch logged whose checkpoint was not written (or was damaged): run again
                    note(
                        f"{self.csv_path} row{'s' if len(past) > 1 else ''} {past[0]}"
                        f"{f'-{past[-1]}' if len(past) > 1 else ''} ({step_key} past the checkpoint's "
                        f"{resume_step}) replaced by the resumed run's"
                    )
                self.rows = [r for n, r in enumerate(self.rows, 1) if n not in past]
            if cut is not None or resume_step is not None:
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
        clean = {str(k): scalar(v) for k, v in row.items()}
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
            self._wandb.log(
                {
                    tb_tag(k): float(v)
                    for k, v in clean.items()
                    if k != self.step_key and isinstance(v, (bool, int, float)) and np.isfinite(v)
                },
                step=int(step),
            )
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
            "" if self.name == "metrics" else f"-{self.name}"
        )
        return wandb.init(
            project="ipk-jax", name=self.dir.name, id=run_id, resume="allow", dir=str(self.dir), config=self._settings()
        )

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
