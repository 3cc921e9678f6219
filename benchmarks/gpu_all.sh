#!/usr/bin/env bash
# Every GPU measurement of the comparison and its speed, in one script, each result written to
# $OUT (or ./gpu_out) as soon as it is measured, so a run cut short keeps what it finished.
#
#   benchmarks/gpu_all.sh [probe|paper|profile|sweep|startup|bench|quick|compile|all] [SECONDS]
#
# probe: one configuration's train_sps epoch with XLA's default command buffers and with while
#        loops and conditionals captured too (CUDA graphs for the whole scan); the faster flags
#        (where the other did not fail and was >= 10% faster) are kept in runs/xla_flags for the
#        parts after it.
# paper: experiments/paper.py (the whole comparison, or the piece PAPER_PIECE names, e.g.
#        PAPER_PIECE="--seeds 0 1") with its state in runs/paper_state, stopped before SECONDS
#        (default 540) have passed; run again on the same machine, it continues.
#        The CSVs, tables and figures (runs/paper_out) are packed into $OUT/paper.tgz every 20 s
#        and at the end.
#        PAPER_ARGS replaces the state options (PAPER_ARGS= : no state saved).
# profile: benchmarks/paper_profile.py on the comparison's program (or PAPER_PIECE's): two epochs
#        timed, a third traced and its kernel time summed by part ($OUT/paper_profile.json), then
#        the same program's epochs with XLA's command buffers off (paper_profile_no_command_buffer.json),
#        stopped before SECONDS.
# sweep: python -m ipk_jax.sweep, IPK-MBPO over D0 (dual ζ rule) and fixed ζ_bas in one program
#        (SWEEP_ARGS replaces the grid; default D0 -3 -2 -1.5 -1 -0.5 and fixed ζ 0.2 0.5 0.8 at
#        D0 -1.5, 5 seeds, Mode II, 30 epochs, the prior, buffer and evaluation as the
#        comparison's: 40 runs; 20 took 8.1 s an epoch on an H200, experiments/results/sweep_d0_zeta),
#        run under `timeout` before SECONDS; its run directory (every configuration's CSV, a row an
#        epoch, then summary.csv and figures) packed into $OUT/sweep.tgz every 20 s and at the end.
# startup: paper.py --compile-only twice (the cache as found, then warm): $OUT/startup_*/startup.json.
# Both leave the persistent cache in $OUT/xla_cache.tgz (if under 16 MB): carried back as
# .gpu/xla_cache.tgz, a later call starts warm.
# bench: train_sps (one configuration, vmapped 16 and 64; profiled: kernels and busy fraction),
#        one configuration at the base commit in .before/ (`git archive BASE ipk_jax benchmarks
#        assets experiments/results/prior.json pyproject.toml | tar -x -C .before`), and with XLA
#        command buffers off and with while loops captured too.
# quick: bench's one-configuration rows alone (before and after, profiled).
# compile: the default `train sim`'s compile time with an empty and a warm cache.
# Each part fits one 10-minute call.
#
# Wheels of the packages the GPU machine lacks are read from .whl/ when it exists.
set -uo pipefail
part=${1:-all} limit=${2:-540}
out=${OUT:-gpu_out}
mkdir -p "$out" runs
export PYTHONUNBUFFERED=1 IPK_JAX_CACHE=$PWD/runs/xla_cache
site=/tmp/site
if [ -d .whl ] && ! python3 -c "import mujoco, mujoco.mjx, distrax, tyro" 2>/dev/null; then
  [ -d $site/mujoco ] || python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target $site .whl/*.whl || exit 1
fi
export PYTHONPATH=$PWD:$site
# the commit that runs: the device's copy of the checkout may carry older git metadata, so the
# caller writes it first (git rev-parse HEAD > .gpu/commit) and carries .gpu
[ -f .gpu/commit ] && export IPK_JAX_COMMIT="$(cat .gpu/commit)"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$out/gpu.txt" 2>&1
started=$(date +%s)
CB_WHILE="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
[ -f runs/xla_flags ] && export XLA_FLAGS="$(cat runs/xla_flags)" && echo "XLA_FLAGS=$XLA_FLAGS" | tee -a "$out/flags.txt"

probe() {
  timeout 180 python benchmarks/train_sps.py --sweep --out "$out/probe_default.json" 2>&1 | tee -a "$out/probe.log"
  XLA_FLAGS="$CB_WHILE" timeout 180 python benchmarks/train_sps.py --sweep --out "$out/probe_cb_while.json" 2>&1 | tee -a "$out/probe.log"
  python3 - "$out" "$CB_WHILE" <<'PY'
import json, pathlib, sys
out, flags = pathlib.Path(sys.argv[1]), sys.argv[2]
def epoch(name):
    try:
        return json.loads((out / name).read_text())["rows"][0]["timed_epoch_s"]
    except (OSError, KeyError, IndexError, ValueError):
        return None
base, cb = epoch("probe_default.json"), epoch("probe_cb_while.json")
print(f"probe: default {base} s, while-loop command buffers {cb} s")
if base and cb and cb < 0.9 * base:
    pathlib.Path("runs/xla_flags").write_text(flags)
PY
}

paper() {
  local budget=$(( limit - ($(date +%s) - started) - 30 ))
  # a persistent cache brought back by an earlier call (.gpu/xla_cache.tgz, carried) starts warm
  [ -f .gpu/xla_cache.tgz ] && [ ! -d runs/xla_cache ] && tar xzf .gpu/xla_cache.tgz -C runs
  # the results under runs/ (ignored): a later call on the same machine keeps them beside the state
  (while sleep 20; do tar czf "$out/paper.tgz.part" -C runs paper_out 2>/dev/null && mv "$out/paper.tgz.part" "$out/paper.tgz"; done) &
  local packer=$!
  python experiments/paper.py ${PAPER_PIECE-} ${PAPER_ARGS---state runs/paper_state --state-every 1} \
    --out runs/paper_out --time-limit "$budget" 2>&1 | tee -a "$out/paper.log"
  kill $packer 2>/dev/null
  tar czf "$out/paper.tgz" -C runs paper_out
  keep_cache
}

SWEEP_GRID="--d0 -3 -2 -1.5 -1 -0.5 --fixed-zeta 0.2 0.5 0.8 --seeds 5 --sim.env.mode distance"
SWEEP_RUN="--sim.train.epochs 30 --sim.train.eval-episodes 4 --sim.sac-algo.replay-capacity 30000
  --sim.prior.table experiments/results/prior.json"

sweep() {
  local budget=$(( limit - ($(date +%s) - started) - 20 ))
  rm -rf runs/sweep_out
  echo "commit ${IPK_JAX_COMMIT:-unknown}" | tee "$out/sweep.log"
  (while sleep 20; do tar czf "$out/sweep.tgz.part" -C runs sweep_out 2>/dev/null && mv "$out/sweep.tgz.part" "$out/sweep.tgz"; done) &
  local packer=$!
  timeout "$budget" python -m ipk_jax.sweep ${SWEEP_ARGS-$SWEEP_GRID $SWEEP_RUN} --sim.run.dir runs/sweep_out \
    --sim.run.no-progress 2>&1 | tee -a "$out/sweep.log"
  kill $packer 2>/dev/null
  tar czf "$out/sweep.tgz" -C runs sweep_out
}

startup() {  # paper.py --compile-only with the cache as found (empty on a fresh machine), then warm
  [ -f .gpu/xla_cache.tgz ] && [ ! -d runs/xla_cache ] && tar xzf .gpu/xla_cache.tgz -C runs
  for which in first second; do
    python experiments/paper.py ${PAPER_PIECE-} --compile-only --out "$out/startup_$which" 2>&1 | tee -a "$out/startup.log"
  done
  keep_cache
}

profile() {
  [ -f .gpu/xla_cache.tgz ] && [ ! -d runs/xla_cache ] && tar xzf .gpu/xla_cache.tgz -C runs
  python benchmarks/paper_profile.py ${PAPER_PIECE-} --out "$out/paper_profile.json" 2>&1 | tee -a "$out/profile.log"
  keep_cache
  local left=$(( limit - ($(date +%s) - started) - 15 ))
  [ $left -gt 60 ] && XLA_FLAGS="--xla_gpu_enable_command_buffer=" timeout $left python benchmarks/paper_profile.py \
    ${PAPER_PIECE-} --no-trace --out "$out/paper_profile_no_command_buffer.json" 2>&1 | tee -a "$out/profile.log"
}

keep_cache() {  # the persistent cache back to this machine, if it fits what a call returns
  tar czf runs/xla_cache.tgz -C runs xla_cache 2>/dev/null
  [ "$(stat -c %s runs/xla_cache.tgz 2>/dev/null || echo 99999999)" -lt 16000000 ] && cp runs/xla_cache.tgz "$out/xla_cache.tgz"
}

bench() {
  local res=benchmarks/results
  # before: the base commit's code, same machine, same run
  local here=$PWD
  (cd .before && PYTHONPATH=$PWD:$site IPK_JAX_CACHE=$here/runs/xla_before python benchmarks/train_sps.py \
     --sweep --profile "$here/runs/prof_before" --out "$out/train_sps_gpu_before.json") 2>&1 | tee -a "$out/bench.log"
  python benchmarks/train_sps.py --sweep 16 64 --profile runs/prof --out "$out/train_sps_gpu.json" 2>&1 | tee -a "$out/bench.log"
  XLA_FLAGS="--xla_gpu_enable_command_buffer=" python benchmarks/train_sps.py --sweep --profile runs/prof_nocb \
     --out "$out/train_sps_gpu_no_command_buffer.json" 2>&1 | tee -a "$out/bench.log"
  XLA_FLAGS="$CB_WHILE" python benchmarks/train_sps.py --sweep --profile runs/prof_cbwhile \
     --out "$out/train_sps_gpu_command_buffer_while.json" 2>&1 | tee -a "$out/bench.log"
}

quick() {  # one configuration before and after, profiled: kernels per update and epoch seconds
  local here=$PWD
  (cd .before && PYTHONPATH=$PWD:$site IPK_JAX_CACHE=$here/runs/xla_before python benchmarks/train_sps.py \
     --sweep --profile "$here/runs/prof_before" --out "$out/train_sps_gpu_before.json") 2>&1 | tee -a "$out/bench.log"
  python benchmarks/train_sps.py --sweep --profile runs/prof --out "$out/train_sps_gpu_x1.json" 2>&1 | tee -a "$out/bench.log"
}

compile() {
  python benchmarks/compile_times.py --epochs 1 --out "$out/compile_times_gpu.json" 2>&1 | tee -a "$out/bench.log"
}

case $part in
  probe) probe ;;
  paper) paper ;;
  startup) startup ;;
  sweep) sweep ;;
  profile) profile ;;
  startup+paper) startup; paper ;;
  bench) bench ;;
  quick) quick ;;
  compile) compile ;;
  probe+paper) probe; [ -f runs/xla_flags ] && export XLA_FLAGS="$(cat runs/xla_flags)"; paper ;;
  all) probe; paper; bench; compile ;;
  *) echo "usage: benchmarks/gpu_all.sh [probe|paper|profile|sweep|startup|startup+paper|probe+paper|bench|quick|compile|all] [SECONDS]" >&2; exit 2 ;;
esac
