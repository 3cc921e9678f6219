"""The default `train sim` run against its SAC-update floor, on the default JAX device.

  python benchmarks/default_run_floor.py [--full] [--out default_run_floor.json]

The default run (IPK-MBPO, 10 epochs of 1000 env steps, G SAC updates per env step, 4 evaluation
episodes an epoch) spends most of its time in SAC updates. In one process this builds its
programs as `train sim` does, runs the first epoch (compile, the basic controller's exploration,
the first learning steps), then times a full learning epoch, its evaluation, and the epoch's SAC
updates alone: the same number of updates with the same batches (`IPKAlgo.sac_inputs`: ζ-weighted
env rows and model rows, the update-time KL) in one jitted scan. The ratio (epoch + evaluation) /
updates alone is what model training, rollouts, the env and evaluation add on top of the floor;
the env's steps and one model training are also timed apart, on the state after the timed epoch.
The full run is estimated from the measured parts: every learning step at the timed epoch's rate
plus every epoch's evaluation; calibration, compiles and the exploration steps before
learning_starts (no updates) are left out (benchmarks/compile_times.py has the compiles). The
timed epoch is the second: the ensemble trains on every real row to convergence, so later epochs'
model training costs more, and the estimate is a lower bound. With --full every epoch of the run
is timed (the programs compiled ahead, so no epoch's time holds a compile) and the whole run's
measured time, its exploration steps included, is set against the floor: no estimate.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import time

from ipk_jax import compile_cache

compile_cache.enable(os.environ.get("IPK_JAX_CACHE"))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from ipk_jax.agents import ensemble  # noqa: E402
from ipk_jax.agents.ipk.agent import real_part  # noqa: E402
from ipk_jax.agents.registry import make_algo, resolve  # noqa: E402
from ipk_jax.commands import SimCommand  # noqa: E402
from ipk_jax.envs import ContinuumEnv  # noqa: E402
from ipk_jax.loops.sim import Trainer  # noqa: E402
from ipk_jax.rundir import read_prior  # noqa: E402

# the simulator's calibrated prior, as the comparisons use it
TABLE = read_prior(pathlib.Path(__file__).parents[1] / "experiments" / "results" / "prior.json")


def timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="default_run_floor.json")
    p.add_argument("--full", action="store_true", help="time every epoch of the default run, not only the second")
    args = p.parse_args()

    cmd = resolve(SimCommand())
    env = ContinuumEnv(cmd.env)
    algo = make_algo(cmd, env.obs_size, env.action_size, TABLE)
    trainer = Trainer(env, algo, cmd.train)
    steps, g = cmd.train.steps_per_epoch, algo.sac_algo.updates_per_step

    def updates_alone(agent, key):
        """One epoch's SAC updates (steps x G), nothing else, from `agent`'s buffers."""
        sample, penalty, _ = algo.sac_inputs(agent)
        ready = jax.numpy.bool_(True)
        return jax.lax.scan(
            lambda s, k: algo.base.learn(s, sample, k, ready, penalty), agent.sac, jax.random.split(key, steps)
        )[0]

    def env_alone(env_state):
        """One epoch's env steps alone (zero actions)."""
        step = jax.vmap(env.step_autoreset)
        zeros = jax.numpy.zeros((cmd.train.num_envs, env.action_size))
        return jax.lax.scan(lambda s, _: (step(s, zeros)[0], None), env_state, None, length=steps)[0]

    def model_training(agent, key):
        """One ensemble training on the real rows, as the epoch runs four times."""
        data = real_part(agent.env_buffer.data)
        inputs, targets = ensemble.make_inputs_targets(data.obs, data.action, data.reward, data.next_obs)
        return ensemble.train(algo.ens_config, agent.model, inputs, targets, agent.env_buffer.size, key)

    state = jax.jit(trainer.init)(jax.random.key(0))
    t0 = time.perf_counter()  # compiled ahead, so the timed epochs hold no compile
    epoch = jax.jit(trainer.epoch).lower(state).compile()
    evaluate = jax.jit(trainer.evaluate).lower(state, jax.random.key(1)).compile()
    compile_s = time.perf_counter() - t0
    epoch_times, eval_times = [], []
    for e in range(cmd.train.epochs if args.full else 2):
        (state, m), epoch_s = timed(epoch, state)  # the first: exploration + the first learning steps
        _, eval_s = timed(evaluate, state, jax.random.key(2 + e))
        epoch_times.append(epoch_s)
        eval_times.append(eval_s)
        print(f"  epoch {e + 1}: {epoch_s:.1f} s + evaluation {eval_s:.1f} s", flush=True)
    floor = jax.jit(updates_alone)
    _, floor_first_s = timed(floor, state.agent, jax.random.key(3))  # compile
    _, floor_s = timed(floor, state.agent, jax.random.key(4))
    timed(jax.jit(env_alone), state.env_state)  # compile
    _, env_s = timed(jax.jit(env_alone), state.env_state)
    timed(jax.jit(model_training), state.agent, jax.random.key(5))  # compile
    (_, fit), model_s = timed(jax.jit(model_training), state.agent, jax.random.key(6))
    learning = cmd.train.epochs * steps - algo.sac_algo.learning_starts  # env steps that update
    # the exploration steps before learning_starts (acting by the prior, no updates) are left out
    run_s = learning * epoch_s / steps + cmd.train.epochs * eval_s
    floor_run_s = learning * g / (steps * g / floor_s)
    row = {
        "updates_per_epoch": steps * g,
        "updates_in_timed_epoch_mean": float(np.asarray(m["update_steps"])),
        "epoch_s": epoch_s,
        "eval_s": eval_s,
        "updates_alone_s": floor_s,
        "updates_per_s_alone": steps * g / floor_s,
        "epoch_plus_eval_vs_floor": (epoch_s + eval_s) / floor_s,
        "epoch_vs_floor": epoch_s / floor_s,
        "full_run_floor_s": floor_run_s,
        "full_run_estimate_s": run_s,
        "epochs_s": epoch_times,
        "evals_s": eval_times,
        "compile_epoch_and_eval_s": compile_s,
        "env_steps_alone_s": env_s,
        "one_model_training_s": model_s,
        "model_epochs_trained": int(fit["epochs_trained"]),
        "real_rows": int(state.agent.env_buffer.size),
        "model_trainings_per_epoch": steps // algo.mbpo.model_train_freq,
        "updates_alone_first_call_s": floor_first_s,
    }
    if args.full:  # measured, not estimated: every epoch and evaluation of the run
        row["full_run_measured_s"] = sum(epoch_times) + sum(eval_times)
        row["full_run_vs_floor"] = row["full_run_measured_s"] / floor_run_s
    meta = {
        "device": jax.devices()[0].device_kind,
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "updates_per_step": g,
        "steps_per_epoch": steps,
        "epochs": cmd.train.epochs,
        "eval_episodes": cmd.train.eval_episodes,
        "learning_starts": algo.sac_algo.learning_starts,
    }
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "rows": [row]}, f, indent=2)
    print(f"device: {meta['device']}; one learning epoch: {steps} env steps, {steps * g} SAC updates")
    print(
        f"  epoch {epoch_s:.1f} s + evaluation {eval_s:.1f} s; its SAC updates alone {floor_s:.1f} s "
        f"({steps * g / floor_s:.0f} updates/s)"
    )
    print(
        f"  timed apart after the epoch: {steps} env steps {env_s:.1f} s; one model training {model_s:.1f} s "
        f"({row['model_epochs_trained']} epochs on {row['real_rows']} real rows; "
        f"{row['model_trainings_per_epoch']} trainings an epoch)"
    )
    print(
        f"  (epoch + evaluation) / updates alone = {row['epoch_plus_eval_vs_floor']:.2f}x "
        f"(epoch alone {row['epoch_vs_floor']:.2f}x)"
    )
    if not args.full:  # the second epoch's rate: later epochs train the model on more rows
        print(
            f"  full default run at the timed epoch's rate (a lower bound), without calibration and compiles: "
            f"{run_s / 60:.1f} min against a floor of {floor_run_s / 60:.1f} min"
        )
    else:
        print(
            f"  full default run measured, every epoch and evaluation (compiles apart, {compile_s:.0f} s): "
            f"{row['full_run_measured_s'] / 60:.1f} min = {row['full_run_vs_floor']:.2f}x the floor"
        )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
