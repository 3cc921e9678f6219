"""experiments/paper.py killed while it saves its state, then the same command: the CSVs an
uninterrupted run writes. On the toy env (`paper.py --toy`), in processes of their own (a kill
ends the process): slow, each process traces the comparison (about a minute on 2 cores)."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

from ipk_jax import checkpoint
from ipk_jax.records import read_csv_rows

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER = ROOT / "experiments" / "paper.py"
TOY = ["--toy", "--epochs", "3", "--steps", "60", "--seeds", "0", "--eval-episodes", "2", "--modes", "distance"]
TOY += ["--variants", "sac", "ipk", "prior"]
VARIANTS = ("sac", "ipk", "prior")

# paper.py, killed (SIGKILL) in the save of epoch 2's state: orbax has written the arrays into
# tmp-2-<pid>, the manifest is next
KILLED_IN_THE_SAVE = """
import os, pathlib, runpy, signal, sys
from ipk_jax import checkpoint

write = checkpoint.atomic_write_text

def killed_in_the_save_of_epoch_2(path, text):
    if pathlib.Path(path).name == "manifest.json" and pathlib.Path(path).parent.name.startswith("tmp-2-"):
        os.kill(os.getpid(), signal.SIGKILL)
    return write(path, text)

checkpoint.atomic_write_text = killed_in_the_save_of_epoch_2
sys.argv = [{paper!r}, *sys.argv[1:]]
runpy.run_path({paper!r}, run_name="__main__")
"""


def paper(*args: str, script: str | None = None) -> subprocess.CompletedProcess:
    command = [sys.executable, "-c", script] if script else [sys.executable, str(PAPER)]
    return subprocess.run([*command, *args], capture_output=True, text=True, timeout=1500, env=dict(os.environ))


def rows(out: pathlib.Path, variant: str) -> list[dict]:
    """A run's CSV rows without its timing, NaN as text (so that equal rows compare equal)."""
    drop = ("steps_per_s", "epoch_seconds")
    path = out / "distance" / variant / "seed0.csv"
    return [{k: "nan" if v != v else v for k, v in r.items() if k not in drop} for r in read_csv_rows(path)]


@pytest.mark.slow  # three processes, each tracing the comparison
def test_a_kill_during_the_state_save_then_the_same_command_writes_an_uninterrupted_runs_csvs(tmp_path):
    whole = paper(*TOY, "--out", str(tmp_path / "whole"))
    assert whole.returncode == 0, whole.stderr[-3000:]
    again = [*TOY, "--out", str(tmp_path / "parts"), "--state", str(tmp_path / "state")]
    killed = paper(*again, script=KILLED_IN_THE_SAVE.format(paper=str(PAPER)))
    assert killed.returncode == -9, killed.stderr[-3000:]
    saved = tmp_path / "state" / "comparison"
    assert checkpoint.all_steps(saved) == [1] and [p.name for p in saved.glob("tmp-2-*")]  # killed mid-save
    go_on = paper(*again)
    assert go_on.returncode == 0, go_on.stderr[-3000:]
    assert "continuing after epoch 1" in go_on.stdout
    for variant in VARIANTS:
        assert rows(tmp_path / "parts", variant) == rows(tmp_path / "whole", variant), variant
        assert len(rows(tmp_path / "whole", variant)) == 3
    assert not list(saved.glob("tmp-*"))  # the half-written save is gone
