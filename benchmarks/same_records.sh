#!/usr/bin/env bash
# benchmarks/same_records.sh ROOT OUT: the same small runs (the test suite's tiny settings) with the code
# at ROOT (a checkout or a `git archive` of another commit), into OUT. Two such folders compared by
# benchmarks/same_records.py show whether a change kept every record bit for bit.
set -x
root=$1 out=$2
rm -rf "$out"
root=$(cd "$root" && pwd); mkdir -p "$out"; out=$(cd "$out" && pwd)
export PYTHONPATH=$root
cd "$out"
TINY_SAC="--sac.hidden 32 32 --sac.batch-size 16 --sac-algo.replay-capacity 256 --sac-algo.initial-exploration 8 --sac-algo.learning-starts 8 --sac-algo.updates-per-step 2 --train.steps-per-epoch 16 --train.num-envs 2 --train.eval-episodes 0"
TINY_IPK="$TINY_SAC --ensemble.members 3 --ensemble.elites 2 --ensemble.hidden 32 32 --ensemble.max-epochs 3 --mbpo.model-train-freq 8 --mbpo.rollout-length 2 --mbpo.rollout-batch 8 --mbpo.epoch-length 16"
python -m ipk_jax.train sim $TINY_IPK --train.epochs 2 --train.eval-episodes 2 --run.dir $out/ipk --run.no-progress > $out/ipk.log 2>&1
python -m ipk_jax.train sim $TINY_IPK --train.epochs 1 --train.eval-episodes 2 --run.dir $out/ipk_res --run.no-progress > $out/ipk_res.log 2>&1
python -m ipk_jax.train sim --resume $out/ipk_res --train.epochs 2 --run.no-progress >> $out/ipk_res.log 2>&1
python -m ipk_jax.train sim --algo sac $TINY_SAC --train.epochs 2 --run.dir $out/sac --run.no-progress > $out/sac.log 2>&1
python -m ipk_jax.train gym --env Pendulum-v1 --train.epochs 2 --train.steps-per-epoch 200 --train.eval-episodes 1 --run.dir $out/gym --run.no-progress > $out/gym.log 2>&1
python -m ipk_jax.train sim --algo basic --run.episodes 2 --run.dir $out/basic --run.no-progress > $out/basic.log 2>&1
python -m ipk_jax.sweep --d0 -3.0 -1.0 --zeta 0.2 0.8 --zeta-rule fixed --seeds 1 --chunk 2 $(echo $TINY_IPK | sed 's/--/--sim./g') --sim.train.epochs 2 --sim.run.dir $out/sweep --sim.run.no-progress > $out/sweep.log 2>&1
python - $root $out > $out/paper.log 2>&1 <<'PY'
import importlib.util, pathlib, sys, time
root, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
sys.path.insert(0, str(root / "tests"))
spec = importlib.util.spec_from_file_location("paper", root / "experiments" / "paper.py")
paper = importlib.util.module_from_spec(spec); spec.loader.exec_module(paper)
from toy import ToyEnv
import numpy as np
TABLE = np.array(((0.0, 1.0), (-1.0, 0.0), (0.0, 1.0), (-1.0, 0.0)), np.float32)
small = "--epochs 2 --steps 60 --seeds 2 --eval-episodes 2 --modes distance --variants sac ipk prior --set sac_algo.initial_exploration=30 sac_algo.learning_starts=30 sac.batch_size=16 sac.hidden=[16,16] mbpo.rollout_batch=8 mbpo.model_train_freq=30 ensemble.max_epochs=1 ensemble.hidden=[8] ensemble.batch_size=8".split()
for name, extra in (("whole", []), ("parts", ["--state", str(out / "pstate"), "--time-limit", "1e-6"]), ("parts", ["--state", str(out / "pstate")])):
    args = paper.parse(small + ["--out", str(out / "paper" / name), *extra])
    print(name, paper.run(args, paper.members_of(args, 4), ToyEnv(), TABLE, time.perf_counter()))
PY
echo "done: $out"
