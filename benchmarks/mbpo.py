"""MBPO's model costs on this machine: ensemble training samples/s and model-rollout transitions/s.

  python benchmarks/mbpo.py [--rows 10000] [--rollout-batch 2000] [--length 20] [--out mbpo.json]

Uses the default ensemble (7 members, 5 elites, 2x256) on the robot's dims (obs 7, action 4), on
synthetic data; one training call is timed after a compile call on the same shapes.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from ipk_jax import compile_cache

compile_cache.enable(os.environ.get("IPK_JAX_CACHE"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from ipk_jax.agents import ensemble  # noqa: E402
from ipk_jax.agents.mbpo import model_rollout  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rows", type=int, default=10_000, help="env-buffer rows the model trains on")
    p.add_argument("--epochs", type=int, default=5, help="training epochs per call (early stopping off)")
    p.add_argument("--rollout-batch", type=int, default=2000)
    p.add_argument("--length", type=int, default=20)
    p.add_argument("--out", default="mbpo.json")
    args = p.parse_args()

    config = ensemble.EnsembleConfig(max_epochs=args.epochs, patience=10**6)
    obs_size, action_size = 7, 4
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    obs = jax.random.normal(k1, (args.rows, obs_size))
    action = jax.random.uniform(k2, (args.rows, action_size), minval=-1, maxval=1)
    next_obs = obs + 0.1 * jnp.tanh(action @ jax.random.normal(k3, (action_size, obs_size)))
    reward = -jnp.sum(next_obs[:, :2] ** 2, axis=1)
    inputs, targets = ensemble.make_inputs_targets(obs, action, reward, next_obs)
    state = ensemble.init(config, jax.random.key(1), obs_size, action_size)
    train = jax.jit(lambda s, k: ensemble.train(config, s, inputs, targets, jnp.int32(args.rows), k))
    jax.block_until_ready(train(state, jax.random.key(2)))  # compile
    t0 = time.perf_counter()
    state, metrics = train(state, jax.random.key(3))
    jax.block_until_ready(metrics)
    train_s = time.perf_counter() - t0
    steps = int(metrics["steps"])
    samples = steps * config.batch_size * config.members

    policy = lambda o, k: jax.random.uniform(k, (o.shape[0], action_size), minval=-1, maxval=1)
    roll = jax.jit(
        lambda s, k: model_rollout.rollout(config, s, policy, obs[: args.rollout_batch], k, length=args.length)
    )
    jax.block_until_ready(roll(state, jax.random.key(4)))  # compile
    t0 = time.perf_counter()
    jax.block_until_ready(roll(state, jax.random.key(5)))
    roll_s = time.perf_counter() - t0
    transitions = args.rollout_batch * args.length

    result = {
        "device": jax.devices()[0].device_kind,
        "train_seconds": train_s,
        "train_gradient_steps": steps,
        "train_samples_per_s": samples / train_s,
        "rollout_seconds": roll_s,
        "rollout_transitions_per_s": transitions / roll_s,
        "args": vars(args),
    }
    print(
        f"device {result['device']}: ensemble training {result['train_samples_per_s']:,.0f} samples/s "
        f"({steps} steps x {config.batch_size} rows x {config.members} members in {train_s:.2f} s); "
        f"model rollouts {result['rollout_transitions_per_s']:,.0f} transitions/s "
        f"({transitions} in {roll_s:.2f} s)"
    )
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
