"""A run directory as the sink of `ipk_jax.experiment.run`: the one place a `sim` or `gym` run's
records are written (docs/run-directories.md)."""

from __future__ import annotations

from typing import Any

from ipk_jax import checkpoint
from ipk_jax.loops.epochs import host_scalars
from ipk_jax.metrics_log import MetricsLogger
from ipk_jax.plot import plot_curves
from ipk_jax.rundir import CHECKPOINTS, RunDir


class RunSink:
    """A run's records in its locked `RunDir`: config.json (the resolved command) and prior.json
    when it starts, then after each epoch its metrics row (`<name>.csv`, TensorBoard, W&B), its
    checkpoint (the newest `keep` kept) and the returns figure. `unit`: what an epoch is called in
    the messages (a robot's are episodes)."""

    def __init__(
        self,
        run: RunDir,
        keep: int = 3,
        wandb: bool = False,
        progress: bool = True,
        plot_ys: tuple[str, ...] = ("train_return", "eval_return"),
        name: str = "metrics",
        unit: str = "epoch",
    ):
        self.run, self.keep_last, self.wandb, self.progress, self.plot_ys = run, keep, wandb, progress, plot_ys
        self.name, self.unit = name, unit
        self.checkpoints = run.path / CHECKPOINTS
        self.logger = self.bar = self.runner = None
        self.row: dict = {}

    def record(self, cmd, prior) -> None:
        """config.json of the command `cmd` as it runs, and prior.json of its `prior` (where given)."""
        if cmd is not None:
            self.run.write_json("config.json", cmd)
        if prior is not None:
            self.run.record_prior(prior)

    def start(self, experiment, state) -> Any:
        from tqdm import tqdm

        self.record(experiment.cmd, experiment.prior)
        if experiment.resume:
            state, _ = checkpoint.restore(self.checkpoints, state)
        runner = self.runner = experiment.runner
        # On resume, rows logged after the checkpoint (an epoch cut short by a crash) are dropped.
        self.logger = MetricsLogger(
            self.run.path,
            name=self.name,
            resume=experiment.resume,
            resume_step=runner.env_steps_of(state) if experiment.resume else None,
            wandb=self.wandb,
        )
        self.title = experiment.name
        self.env_steps = runner.env_steps_of(state)
        self.bar = tqdm(
            total=experiment.epochs * runner.steps_per_epoch,
            initial=runner.epoch_of(state) * runner.steps_per_epoch,
            disable=not self.progress,
            unit="step",
            desc=experiment.name,
            dynamic_ncols=True,
        )
        return state

    def log(self, state, metrics: dict, seconds: float) -> None:
        row = host_scalars(metrics)
        # the env steps it took (an episode's may be fewer than `steps_per_epoch`)
        env_steps, self.env_steps = self.env_steps, self.runner.env_steps_of(state)
        row["steps_per_s"] = (self.env_steps - env_steps) / seconds
        row["epoch_seconds"] = seconds
        self.logger.log(row)
        self.row = row

    def meta(self, state) -> dict:
        """The metadata saved with the checkpoint of `state`."""
        return {"epoch": self.runner.epoch_of(state), "env_steps": self.runner.env_steps_of(state)}

    def _save(self, state):
        return checkpoint.save(
            self.checkpoints, self.runner.epoch_of(state), state, self.meta(state), keep=self.keep_last
        )

    def save(self, state) -> bool:
        self._save(state)
        return True

    def show(self, state) -> None:
        self.bar.update(self.runner.steps_per_epoch)
        shown = {k: self.row[k] for k in ("train_return", "eval_return") if k in self.row}
        self.bar.set_postfix({**{k: f"{v:.1f}" for k, v in shown.items()}, "sps": f"{self.row['steps_per_s']:.0f}"})
        plot_curves(
            self.logger.csv_path,
            self.run.path / "returns.png",
            x="env_steps",
            ys=tuple(y for y in self.plot_ys if y in self.row),
            title=self.title,
        )

    def where(self, state) -> str:
        return f"the checkpoint {self.checkpoints / str(self.runner.epoch_of(state))}"

    def keep(self, state, saved: bool, why: str) -> None:
        path = self.checkpoints / str(self.runner.epoch_of(state)) if saved else self._save(state)
        print(
            f"\n{why}: saved {self.unit} {self.runner.epoch_of(state)} at {path}; continue with --resume {self.run.path}"
        )

    def close(self) -> None:
        if self.logger is not None:
            self.logger.close()
        if self.bar is not None:
            self.bar.close()
