"""The robot's loop against the simulator: what `train real --camera sim --port sim` runs reach.

  python experiments/robot_loop.py --runs runs/robot_loop [--out experiments/results/robot_loop]
      [--sim-keys 8] [--record experiments/results/paper]
  python experiments/robot_loop.py --rates 0.25 0.3333333 0.5 [--mode tracking] [--routes 16]

For every run directory under --runs (each a `train real --camera sim --port sim` run): its
`episodes.csv` and `config.json` are copied to <out>/<name>/. Then:

- basic-controller runs: the simulator's basic controller (`ContinuumEnv.step`, the same mode and
  target motion) on the same routes (`episodes.csv`'s `route`, drawn as the run's simulated rig
  drew them: `sim_world.route_key`), `--sim-keys` episodes a route (the rule picks its motors at
  random), kept in <out>/<name>/simulator.csv (read back on a later call); per route the loop's
  return minus the simulator's mean, with a percentile bootstrap 95% CI over routes, and the
  ratio of the means;
- learning runs (`--algo ipk` etc.): episode return against env steps, beside the training return
  of the same algorithm in the record (`train sim`'s program, Mode I, 5 seeds, one epoch = 1,000
  env steps) at the same steps: each run's mean over the last 2,000 steps, and per 1,000 steps.

Writes <out>/summary.json, <out>/summary.md and <out>/learning.png (one figure: return against
env steps, higher is better; the loop's seeds as lines, the record's mean over seeds with its
95% bootstrap band).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import pathlib
import shutil
import sys

import numpy as np

EXPERIMENTS = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(EXPERIMENTS))

from paper_report.statistics import mean_band, paired_difference, rng_for  # noqa: E402

LAST_STEPS = 2000
RECORD_ALGO = {"ipk": "ipk", "mbpo": "mbpo", "sac": "sac", "basic": "basic"}


def read_rows(path: pathlib.Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: _number(v) for k, v in row.items()} for row in csv.DictReader(f)]


def _number(value: str):
    try:
        return float(value)
    except (TypeError, ValueError):
        return value


def simulator_basic(env_config: dict, seed: int, routes: list[int], keys: int, task_length: int) -> np.ndarray:
    """(routes, keys) returns of the simulator's basic controller from the run's routes."""
    return simulator_basic_episodes(env_config, seed, routes, keys, task_length)["return"]


def simulator_basic_episodes(env_config: dict, seed: int, routes: list[int], keys: int, task_length: int) -> dict:
    """The simulator's basic controller from routes `routes` of a rig of seed `seed`, `keys` episodes
    a route: {"return", "waypoints", "finished", "lost"}, each (routes, keys)."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from ipk_jax import compile_cache
    from ipk_jax.envs import ContinuumEnv, EnvConfig
    from ipk_jax.priors.basic import basic_action
    from ipk_jax.records import from_jsonable
    from ipk_jax.robot.sim_world import route_key

    compile_cache.enable(None)
    config = dataclasses.replace(from_jsonable(EnvConfig, env_config), task_length=task_length)
    env = ContinuumEnv(config)
    table = jnp.asarray(((0.0, 1.0), (-1.0, 0.0), (0.0, 1.0), (-1.0, 0.0)), jnp.float32)

    def episode(start_key, key):
        state = env.reset(start_key)

        def body(carry, k):
            s, alive, out = carry
            s, _, reward, terminated, truncated, info = env.step(s, basic_action(table, s.obs, k))
            out = {
                "return": out["return"] + jnp.where(alive, reward, 0.0),
                "waypoints": jnp.where(alive, info["waypoint"] + info["finished"], out["waypoints"]),
                "finished": out["finished"] | (alive & info["finished"]),
                "lost": out["lost"] | (alive & info["lost"]),
            }
            return (s, alive & ~terminated & ~truncated, out), None

        zero = {"return": 0.0, "waypoints": jnp.int32(0), "finished": jnp.bool_(False), "lost": jnp.bool_(False)}
        (_, _, out), _ = jax.lax.scan(body, (state, jnp.bool_(True), zero), jax.random.split(key, task_length))
        return out

    starts = jnp.stack([route_key(seed, r) for r in routes])
    draws = jax.random.split(jax.random.key(seed + 1000), (len(routes), keys))
    run = jax.jit(jax.vmap(jax.vmap(episode, in_axes=(None, 0)), in_axes=(0, 0)))
    return {k: np.asarray(v) for k, v in run(starts, draws).items()}


def rates_table(mode: str, rates: list[float], routes: int) -> str:
    """The basic controller on the simulator under `advance` and `clock` at each rate, on routes
    0..routes-1 of seed 0, one episode a route: the table of docs/robot.md, "How the target moves"."""
    lines = [
        "| motion | basic controller's return | waypoints counted | route finished | lost |",
        "|---|---|---|---|---|",
    ]
    for rate in [None, *rates]:
        env = {"mode": mode} if rate is None else {"mode": mode, "target_motion": "clock", "target_rate": rate}
        out = simulator_basic_episodes(env, 0, list(range(routes)), 1, 300)
        ret = out["return"].ravel()
        lines.append(
            f"| {'advance' if rate is None else f'clock, {rate:.3g} a step'} | {ret.mean():.0f} ({ret.min():.0f}-{ret.max():.0f}) | "
            f"{out['waypoints'].mean():.1f} | {int(out['finished'].sum())} of {routes} | {int(out['lost'].sum())} |"
        )
    return "\n".join(lines)


def simulator_side(path: pathlib.Path, env: dict, seed: int, routes: list[int], keys: int) -> np.ndarray:
    """(routes, keys) simulator returns on a run's routes: read back from `path` (route, key,
    return) when it holds these routes and keys, else computed (`simulator_basic`) and written."""
    if path.is_file():
        rows = read_rows(path)
        table = {(int(r["route"]), int(r["key"])): r["return"] for r in rows}
        if set(table) == {(r, k) for r in routes for k in range(keys)}:
            return np.array([[table[r, k] for k in range(keys)] for r in routes])
    sim = simulator_basic(env, seed, routes, keys, int(env["task_length"]))
    with open(path, "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["route", "key", "return"])
        out.writerows([r, k, f"{sim[i, k]:.4f}"] for i, r in enumerate(routes) for k in range(keys))
    return sim


def record_train_return(record: pathlib.Path, mode: str, algo: str) -> np.ndarray | None:
    """(seeds, epochs) training return of `algo` in the record, or None."""
    folder = record / mode / algo
    seeds = sorted(folder.glob("seed*.csv")) if folder.is_dir() else []
    if not seeds:
        return None
    rows = [read_rows(p) for p in seeds]
    n = min(len(r) for r in rows)
    return np.array([[float(r[e]["train_return"]) for e in range(n)] for r in rows])


def summarise(runs: pathlib.Path, out: pathlib.Path, keys: int, record: pathlib.Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    summary: dict = {"basic": {}, "learning": {}}
    learning: dict[str, list] = {}
    for run in sorted(p for p in runs.iterdir() if (p / "episodes.csv").is_file() and (p / "config.json").is_file()):
        dest = out / run.name
        dest.mkdir(exist_ok=True)
        for name in ("episodes.csv", "config.json"):
            shutil.copy(run / name, dest / name)
        config = json.loads((run / "config.json").read_text())
        rows = [r for r in read_rows(run / "episodes.csv") if r.get("outcome") != "aborted"]
        env = config["env"]
        key = f"{env['mode']}/{env.get('target_motion', 'advance')}"
        if config["algo"] == "basic":
            loop = np.array([r["episode_return"] for r in rows])
            routes = [int(r["route"]) for r in rows]
            sim = simulator_side(dest / "simulator.csv", env, int(config["run"]["seed"]), routes, keys)
            d = paired_difference(loop[:, None], sim.mean(axis=1, keepdims=True), rng_for(0, run.name))
            summary["basic"][run.name] = {
                "task": key,
                "realtime": bool(config.get("realtime")),
                "episodes": len(loop),
                "loop_returns": [round(float(v), 1) for v in loop],
                "loop_mean": float(loop.mean()),
                "sim_mean_per_route": [round(float(v), 1) for v in sim.mean(axis=1)],
                "sim_mean": float(sim.mean()),
                "ratio": float(loop.mean() / sim.mean()) if sim.mean() > 0 else None,  # of positive means only
                "loop_minus_sim": {k: d[k] for k in ("mean", "low", "high", "ahead", "n")},
                "loop_waypoints_mean": float(np.mean([r["waypoints"] for r in rows])),
                "period_p99_max_s": _max(rows, "period_p99_s"),
                "period_max_s": _max(rows, "period_max_s"),
            }
        else:
            steps = np.array([r["env_steps"] for r in rows])
            ret = np.array([r["episode_return"] for r in rows])
            last = ret[steps > steps.max() - LAST_STEPS] if len(steps) else ret
            entry = {
                "task": key,
                "algo": config["algo"],
                "seed": int(config["run"]["seed"]),
                "realtime": bool(config.get("realtime")),
                "env_steps": int(steps.max()) if len(steps) else 0,
                "episodes": len(rows),
                "last_2000_steps_mean": float(last.mean()) if len(last) else math.nan,
                "per_1000_steps": {
                    str(k + 1): float(ret[(steps > 1000 * k) & (steps <= 1000 * (k + 1))].mean())
                    for k in range(int(math.ceil(steps.max() / 1000)) if len(steps) else 0)
                    if ((steps > 1000 * k) & (steps <= 1000 * (k + 1))).any()
                },
                "wall_s": float(sum(r.get("episode_seconds", 0.0) + r.get("zero_seconds", 0.0) for r in rows)),
                "period_p99_max_s": _max(rows, "period_p99_s"),
                "period_max_s": _max(rows, "period_max_s"),
                "updates_per_step_mean": _mean(rows, "updates_per_step"),
            }
            summary["learning"][run.name] = entry
            if config.get("init_from") is None:  # a run from another's learned state is not a curve from step 0
                learning.setdefault(f"{config['algo']} {key}", []).append((run.name, steps, ret, config))
    summary["record"] = {}
    for label, items in learning.items():
        algo, key = label.split(" ")
        mode = key.split("/")[0]
        rec = record_train_return(record, mode, RECORD_ALGO.get(algo, algo)) if key.endswith("advance") else None
        if rec is not None:
            summary["record"][label] = {
                "per_1000_steps_mean": [round(float(v), 1) for v in rec.mean(axis=0)[:10]],
                "epochs_9_10_mean": float(rec[:, 8:10].mean()),
                "seeds": int(rec.shape[0]),
            }
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    (out / "summary.md").write_text(markdown(summary))
    basic = [b["loop_mean"] for b in summary["basic"].values() if b["task"] == "tracking/advance"]
    figure(learning, record, out / "learning.png", basic)
    return summary


def _max(rows, name):
    vals = [r[name] for r in rows if isinstance(r.get(name), float) and math.isfinite(r[name])]
    return max(vals) if vals else None


def _mean(rows, name):
    vals = [r[name] for r in rows if isinstance(r.get(name), float) and math.isfinite(r[name])]
    return float(np.mean(vals)) if vals else None


def markdown(summary: dict) -> str:
    lines = ["# The robot's loop against the simulator", "", "Made by `python experiments/robot_loop.py`.", ""]
    if summary["basic"]:
        lines += [
            "## The basic controller, same routes",
            "",
            "| run | task | episodes | loop mean | simulator mean (same routes) | ratio | loop − simulator [95% CI] |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, b in summary["basic"].items():
            d = b["loop_minus_sim"]
            lines.append(
                f"| {name} | {b['task']}{' real time' if b['realtime'] else ''} | {b['episodes']} | "
                f"{b['loop_mean']:.1f} | {b['sim_mean']:.1f} | {_fmt(b['ratio'], 2)} | "
                f"{d['mean']:+.1f} [{d['low']:+.1f}, {d['high']:+.1f}] |"
            )
        lines.append("")
    if summary["learning"]:
        lines += [
            "## Learning on the loop",
            "",
            "| run | task | env steps | episodes | last 2,000 steps mean | p99 period max (s) | max period (s) | G achieved |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for name, e in summary["learning"].items():
            lines.append(
                f"| {name} | {e['task']}{' real time' if e['realtime'] else ''} | {e['env_steps']} | {e['episodes']} | "
                f"{e['last_2000_steps_mean']:.1f} | {_fmt(e['period_p99_max_s'])} | {_fmt(e['period_max_s'])} | "
                f"{_fmt(e['updates_per_step_mean'], 2)} |"
            )
        lines.append("")
        for label, r in summary["record"].items():
            lines.append(
                f"The record's `{label}` training return per 1,000 steps (mean of {r['seeds']} seeds): "
                + ", ".join(f"{v:.0f}" for v in r["per_1000_steps_mean"])
                + f"; epochs 9-10 (steps 8,000-10,000): {r['epochs_9_10_mean']:.1f}."
            )
        lines.append("")
    return "\n".join(lines)


def _fmt(value, digits=3):
    return "–" if value is None else f"{value:.{digits}f}"


def figure(learning: dict, record: pathlib.Path, path: pathlib.Path, basic: list[float]) -> None:
    if not learning:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, items) in enumerate(sorted(learning.items())):
        c = colours[i % len(colours)]
        labelled = set()
        for name, steps, ret, config in items:
            rt = " (real time)" if config.get("realtime") else " (lock-step)"
            style = ":" if config.get("realtime") else "-"
            ax.plot(
                steps, ret, style, color=c, alpha=0.6, lw=1.2, label=None if rt in labelled else f"loop: {label}{rt}"
            )
            labelled.add(rt)
        algo, key = label.split(" ")
        rec = (
            record_train_return(record, key.split("/")[0], RECORD_ALGO.get(algo, algo))
            if key.endswith("advance")
            else None
        )
        if rec is not None:
            mean, low, high = mean_band(rec[:, :10], rng_for(0, label))
            x = 1000 * np.arange(1, len(mean) + 1)
            ax.plot(x, mean, "o-", color=c, lw=2, label=f"train sim: {label} (record, {rec.shape[0]} seeds)")
            ax.fill_between(x, low, high, color=c, alpha=0.15)
    if basic:
        ax.axhline(
            np.mean(basic),
            color="grey",
            ls="--",
            lw=1.2,
            label=f"basic controller on the loop ({len(basic)} runs x 8 episodes)",
        )
    ax.set_xlabel("env steps")
    ax.set_ylabel("episode return (higher is better)")
    ax.set_title("IPK-MBPO on the robot's sim-backed loop beside train sim's training return (Mode I)", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(fig)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=pathlib.Path)
    parser.add_argument(
        "--rates", type=float, nargs="+", help="instead: the basic controller on the simulator at these clock rates"
    )
    parser.add_argument("--mode", default="tracking", choices=("tracking", "distance"), help="with --rates")
    parser.add_argument("--routes", type=int, default=16, help="with --rates")
    parser.add_argument("--out", type=pathlib.Path, default=EXPERIMENTS / "results" / "robot_loop")
    parser.add_argument("--sim-keys", type=int, default=8)
    parser.add_argument("--record", type=pathlib.Path, default=EXPERIMENTS / "results" / "paper")
    args = parser.parse_args(argv)
    if args.rates:
        if min(args.rates) <= 0 or args.routes < 1:
            parser.error("--rates must be > 0 and --routes >= 1")
        print(rates_table(args.mode, args.rates, args.routes))
        return
    if args.runs is None or not args.runs.is_dir():
        parser.error(f"--runs: a directory of train real runs is needed (or --rates), got {args.runs}")
    if args.sim_keys < 1:
        parser.error(f"--sim-keys must be >= 1, got {args.sim_keys}")
    summary = summarise(args.runs, args.out, args.sim_keys, args.record)
    print((args.out / "summary.md").read_text())
    del summary


if __name__ == "__main__":
    main()
