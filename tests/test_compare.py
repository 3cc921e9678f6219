"""experiments/compare.py on the engine (`ipk_jax.family`), on the toy env: its variants x seeds
write <out>/<variant>/seed<k>.csv, one row an epoch, and a run stopped after an epoch and continued
from --state writes the rows of an uninterrupted one."""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import pathlib

from test_evaluation import SMALL
from toy import TABLE, ToyEnv

from ipk_jax.family import Member, with_overrides
from ipk_jax.records import read_csv_rows

ROOT = pathlib.Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("compare", ROOT / "experiments" / "compare.py")
compare = importlib.util.module_from_spec(spec)
spec.loader.exec_module(compare)


def go(out: pathlib.Path, epochs: int, state: pathlib.Path | None = None) -> None:
    args = argparse.Namespace(mode="tracking", epochs=epochs, steps=60, seeds=2, eval_episodes=2, out=out, state=state)
    members = []
    for name in ("sac", "ipk"):
        cmd = dataclasses.replace(
            compare.variant_command(name, args), **{k: v for k, v in SMALL.items() if k != "train"}
        )
        cmd = with_overrides(cmd, {"sac_algo.learning_starts": 36, "sac_algo.replay_capacity": 128})
        members += [Member(name, cmd, s) for s in range(args.seeds)]
    compare.run_members(members, ToyEnv(), TABLE, args)


def interrupt(sink, states):
    raise KeyboardInterrupt


def test_variants_by_seeds_write_a_csv_each_and_continue_from_the_state(tmp_path, monkeypatch):
    go(tmp_path / "whole", epochs=2)
    with monkeypatch.context() as m:  # Ctrl-C after epoch 1 (its state saved)
        m.setattr(compare.CompareSink, "show", interrupt)
        go(tmp_path / "parts", epochs=2, state=tmp_path / "state")
    assert len(read_csv_rows(tmp_path / "parts" / "ipk" / "seed0.csv")) == 1
    go(tmp_path / "parts", epochs=2, state=tmp_path / "state")  # continues after epoch 1
    drop = ("steps_per_s", "epoch_seconds")

    def rows(run, variant, seed):  # NaN (SAC's ζ) as text, so that equal rows compare equal
        return [
            {k: "nan" if v != v else v for k, v in r.items() if k not in drop}
            for r in read_csv_rows(tmp_path / run / variant / f"seed{seed}.csv")
        ]

    for variant in ("sac", "ipk"):
        for seed in (0, 1):
            assert len(rows("whole", variant, seed)) == 2
            assert rows("whole", variant, seed) == rows("parts", variant, seed), (variant, seed)
    assert rows("whole", "ipk", 0) != rows("whole", "ipk", 1)  # each seed its own run
