"""Stable-Baselines3 SAC with its defaults on this project's gymnasium env, as a reference point for
the project's own SAC at the same env, seeds and env-step budget.

The results in experiments/results/standard_sac/ came from

  python experiments/standard_sac.py --seeds 5 --epochs 10 --steps 1000
  python experiments/standard_sac.py --env-id ipk_jax/ContinuumDistance-v0 --seeds 5 --epochs 6

`SAC("MlpPolicy", env)` with SB3's defaults (one gradient step per env step, batch 256, lr 3e-4,
buffer 1e6, tau 0.005, gamma 0.99, ent_coef "auto", target entropy -dim(A) = -4), except
`learning_starts=600`: 600 uniform random steps first, as this project's trainer does.

Per seed k writes <out>/<mode>/seed<k>.csv, one row per epoch of `--steps` env steps:
  train_return, train_task_length  mean return / length of the training episodes that ended in the
                                   epoch, excluding those that started in the uniform exploration
                                   (env step < 600); NaN if none
  eval_return, eval_task_length    mean of `--eval-episodes` deterministic episodes on a separate
                                   env instance seeded per epoch (not counted in the budget)
"""

from __future__ import annotations

import argparse
import csv
import math
import pathlib
import time

from ipk_jax import compile_cache

compile_cache.enable()

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from stable_baselines3 import SAC  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

import ipk_jax.envs.gym_env  # noqa: E402,F401  (registers the ids)

MODES = {"ipk_jax/ContinuumTracking-v0": "tracking", "ipk_jax/ContinuumDistance-v0": "distance"}
COLUMNS = (
    "epoch",
    "env_steps",
    "episodes",
    "train_return",
    "train_task_length",
    "eval_return",
    "eval_task_length",
    "eval_return_min",
    "eval_return_max",
    "ent_coef",
    "wall_s",
)


def evaluate(model, env, episodes: int, seed: int) -> tuple[list[float], list[int]]:
    returns, lengths = [], []
    obs, _ = env.reset(seed=seed)
    for _ in range(episodes):
        ret, length, done = 0.0, 0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            ret, length, done = ret + reward, length + 1, terminated or truncated
        returns.append(ret)
        lengths.append(length)
        obs, _ = env.reset()
    return returns, lengths


class EpochLog(BaseCallback):
    """Collects finished training episodes; at the end of every epoch evaluates and writes a CSV row."""

    def __init__(self, args, eval_env, seed: int, path: pathlib.Path):
        super().__init__()
        self.args, self.eval_env, self.seed, self.path = args, eval_env, seed, path
        self.episodes: list[tuple[float, int]] = []
        self.rows: list[dict] = []
        self.t0 = time.time()

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            ep = info.get("episode")
            if ep is not None and self.num_timesteps - ep["l"] >= self.args.learning_starts:
                self.episodes.append((float(ep["r"]), int(ep["l"])))
        if self.num_timesteps % self.args.steps == 0:
            self._end_epoch(self.num_timesteps // self.args.steps)
        return True

    def _end_epoch(self, epoch: int) -> None:
        rets, lens = evaluate(self.model, self.eval_env, self.args.eval_episodes, 10_000 * (self.seed + 1) + epoch)
        train_r = [r for r, _ in self.episodes]
        train_l = [n for _, n in self.episodes]
        row = dict(
            epoch=epoch,
            env_steps=self.num_timesteps,
            episodes=len(self.episodes),
            train_return=np.mean(train_r) if train_r else math.nan,
            train_task_length=np.mean(train_l) if train_l else math.nan,
            eval_return=np.mean(rets),
            eval_task_length=np.mean(lens),
            eval_return_min=min(rets),
            eval_return_max=max(rets),
            ent_coef=float(torch.exp(self.model.log_ent_coef.detach()).item()),
            wall_s=round(time.time() - self.t0, 1),
        )
        self.rows.append(row)
        self.episodes = []
        with open(self.path, "w", newline="") as f:  # rewritten every epoch: partial runs keep their rows
            writer = csv.DictWriter(f, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerows(self.rows)
        print(
            f"seed {self.seed} epoch {epoch:2d} steps {self.num_timesteps:6d} episodes {row['episodes']:2d} "
            f"train {row['train_return']:8.1f} (len {row['train_task_length']:5.1f}) "
            f"eval {row['eval_return']:8.1f} (len {row['eval_task_length']:5.1f}) "
            f"alpha {row['ent_coef']:.3f} {row['wall_s']:7.1f} s",
            flush=True,
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env-id", default="ipk_jax/ContinuumTracking-v0", choices=sorted(MODES))
    p.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--steps", type=int, default=1000, help="env steps per epoch")
    p.add_argument("--learning-starts", type=int, default=600)
    p.add_argument("--eval-episodes", type=int, default=4)
    p.add_argument("--out", default="experiments/results/standard_sac")
    args = p.parse_args()

    torch.set_num_threads(1)
    out = pathlib.Path(args.out) / MODES[args.env_id]
    out.mkdir(parents=True, exist_ok=True)
    for seed in range(args.seeds):
        env, eval_env = gymnasium.make(args.env_id), gymnasium.make(args.env_id)
        model = SAC("MlpPolicy", env, learning_starts=args.learning_starts, seed=seed, device="cpu")
        model.learn(args.epochs * args.steps, callback=EpochLog(args, eval_env, seed, out / f"seed{seed}.csv"))
        env.close()
        eval_env.close()


if __name__ == "__main__":
    main()
