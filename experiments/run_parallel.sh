#!/usr/bin/env bash
# Run several comparison variants at once, one process each, on the same GPU (each process runs
# one variant's seeds vmapped; the GPU is mostly idle between one program's small kernels, so
# processes side by side finish sooner than one after another), then draw the figures.
#
#   experiments/run_parallel.sh OUT MODE EPOCHS SEEDS VARIANT [VARIANT ...]
#   e.g. experiments/run_parallel.sh experiments/results/baselines/tracking tracking 10 5 basic sac sac_g20 mbpo
#
# Logs go to OUT/logs/VARIANT.log. With SNAPSHOT=FILE.tgz set, OUT is also packed into that file
# every 15 s (written whole, then renamed), so a run cut off by a time limit still leaves every
# finished epoch's CSV behind. With STATE=DIR set, each variant's trainer state is checkpointed in
# DIR after every epoch, and a rerun with the same STATE and OUT continues where it stopped.
set -uo pipefail
out=$1 mode=$2 epochs=$3 seeds=$4
shift 4
mkdir -p "$out/logs"
if [ -n "${SNAPSHOT:-}" ]; then
  (while sleep 15; do tar czf "$SNAPSHOT.part" -C "$(dirname "$out")" "$(basename "$out")" && mv "$SNAPSHOT.part" "$SNAPSHOT"; done) &
  snapshotter=$!
  trap 'kill $snapshotter 2>/dev/null' EXIT
fi
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # the processes share the GPU's memory
for variant in "$@"; do
  python experiments/compare.py --out "$out" --mode "$mode" --epochs "$epochs" --seeds "$seeds" \
    --prior experiments/results/prior.json --variants "$variant" ${STATE:+--state "$STATE"} >> "$out/logs/$variant.log" 2>&1 &
done
status=0
for job in $(jobs -p); do [ "${snapshotter:-}" = "$job" ] || wait "$job" || status=1; done
python experiments/compare.py --out "$out" --mode "$mode" --plot-only > "$out/logs/plot.log" 2>&1 || status=1
if [ -n "${SNAPSHOT:-}" ]; then tar czf "$SNAPSHOT.part" -C "$(dirname "$out")" "$(basename "$out")" && mv "$SNAPSHOT.part" "$SNAPSHOT"; fi
exit $status
