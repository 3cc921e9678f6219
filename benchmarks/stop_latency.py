"""How long Ctrl-C takes to stop a `train sim` run: SIGINT some seconds into its second epoch, then
the seconds to the answer line on stderr, to the last line (the resume command) and to the exit.

  python benchmarks/stop_latency.py [--into 26] [-- TRAIN SIM FLAGS ...]

The run goes into a temporary directory (default settings unless flags follow `--`); the first epoch
includes the compile (cached after the first run). Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import signal
import subprocess
import sys
import tempfile
import threading
import time


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--into", type=float, default=26.0, help="seconds into the second epoch to send SIGINT")
    p.add_argument("flags", nargs="*", help="flags of `train sim` (after --)")
    args = p.parse_args()
    run = pathlib.Path(tempfile.mkdtemp(prefix="stop-latency-")) / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ipk_jax.train", "sim", "--run.dir", str(run), "--run.no-progress", *args.flags],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        # a background job ignores SIGINT: take it as a terminal does
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    lines: list[tuple[float, str]] = []
    reader = threading.Thread(target=lambda: lines.extend((time.perf_counter(), x.rstrip()) for x in proc.stderr))
    reader.start()
    t_start, csv = time.perf_counter(), run / "metrics.csv"
    while not (csv.exists() and len(csv.read_text().splitlines()) >= 2):  # the first epoch's row
        if proc.poll() is not None:
            sys.exit(f"the run ended before its first epoch did (status {proc.returncode})")
        time.sleep(0.2)
    first_epoch_s = time.perf_counter() - t_start
    time.sleep(args.into)
    t_signal = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    proc.wait()
    exit_s = time.perf_counter() - t_signal
    reader.join()
    after = [(t - t_signal, line) for t, line in lines if t >= t_signal]
    answer = next(((s, line) for s, line in after if line.startswith("stopping:")), (None, None))
    print(
        json.dumps(
            {
                "first_epoch_s": round(first_epoch_s, 1),
                "into_s": args.into,
                "answer_s": None if answer[0] is None else round(answer[0], 2),
                "answer": answer[1],
                "last_line_s": round(after[-1][0], 2) if after else None,
                "last_line": after[-1][1] if after else None,
                "exit_s": round(exit_s, 2),
                "status": proc.returncode,
                "lock_left": (run / ".lock").exists(),
            }
        )
    )


if __name__ == "__main__":
    main()
