"""Minimal reproducer: jaxlib's batched CPU Cholesky deadlocks XLA:CPU's intra-op thread pool.

  timeout 120 python benchmarks/xla_cpu_hang_repro.py                 # 4 x batch 16 of 40x40: hangs
  timeout 120 python benchmarks/xla_cpu_hang_repro.py --batch 10      # inline path: finishes
  timeout 120 python benchmarks/xla_cpu_hang_repro.py --branches 1    # one factorisation at a time: finishes

What it shows (measured here, jax/jaxlib 0.10.2, 2 cores shared with other jobs, --stall-s 10):
it is a race, so counts: 4 branches of batch 16 hung in 3 of 3 runs, 2 branches in 3 of 6 and
2 branches of batch 11 in 2 of 2 (after 5-11,000 calls); 2 branches of batch 9 or 10, and
--branches 1, ran all 20,000 calls in 2 of 2 runs each. `XLA_FLAGS=--xla_cpu_multi_thread_eigen=false`
hung too (1 of 1). Exits 0 when every call finishes, 1 when no call finishes for --stall-s.

This is the 16-configuration CPU sweep hang of `benchmarks/train_sps.py --sweep 16`: the MJX
step of the robot (nv = 40, Newton solver, implicitfast integrator) factors 40x40 matrices with
`jax.scipy.linalg.cho_factor`, vmapped over the sweep, and `step_autoreset`'s step and reset
factor independently, so two factorisations can run at once. gdb on the hung sweep (and on this script) shows both
`tf_XLAEigen` threads in `BlockingCounter::Wait <- jax::ParallelBatchMap <-
jax::CholeskyFactorization <- lapack_spotrf_ffi <- CustomCallThunk::Execute`, entered as the
continuation of a parallel kernel (`xla::cpu::Worker::Parallelize`), and the main thread in
`BlockUntilReady`. A sweep of 4 configurations (batch 4, run inline) never hung;
`ipk_jax.family` (the engine of the sweep and the comparisons) therefore runs many runs on the CPU
as a `lax.map` over vmapped chunks whose batch stays on the inline path
(`family.lapack_inline_batch(nv)`: 10 runs of one env each here).

Issue text for jax-ml/jax (not filed from here):

  Title: CPU: batched jnp.linalg.cholesky deadlocks when two factorisations run at once
  (ParallelBatchMap waits on the pool it runs on)

  jax/jaxlib 0.10.2, CPU backend, 2-core x86-64 Linux. A jitted function with two or more independent
  batched Cholesky factorisations (16 x 40 x 40 float32 each; 4 hang sooner), each fed by an elementwise
  kernel large enough for XLA to split over the intra-op pool, hangs after a few thousand
  calls (script below). All threads then sit idle: both intra-op workers (`tf_XLAEigen`) in
  `absl::BlockingCounter::Wait` under `jax::ParallelBatchMap` <- `CholeskyFactorization` <-
  `lapack_spotrf_ffi` <- `xla::ffi::InvokeAsync` <- `CustomCallThunk::Execute`, the caller in
  `BlockUntilReady`. `--xla_cpu_multi_thread_eigen=false` does not help.

  Reading the disassembly of `CholeskyFactorization<F32>::Kernel`: with T >= 2 pool threads,
  cost = floor(n^3 / 3) and batch * cost >= 200000, the batch is cut into chunks of
  max(ceil(batch / T), ceil(200000 / cost)) matrices that are scheduled on the FFI's intra-op
  thread pool, and the kernel blocks until they finish. The kernel itself runs on that pool
  whenever the thunk executor continues on a worker, so once every worker is inside such a
  wait, the scheduled chunks can never run. For n = 40 the split starts at batch 11: batch 10
  or less, or one factorisation at a time, never hung. LU, eig, eigh and Hessenberg call the
  same `ParallelBatchMap` and should deadlock the same way. Expected: a kernel that waits on
  the pool runs pending chunks itself (or runs inline when called from a pool thread).

  [the script below]
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time

import jax
import jax.numpy as jnp


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=16, help="matrices per factorisation")
    p.add_argument("--n", type=int, default=40, help="matrix order (the robot's nv)")
    p.add_argument("--branches", type=int, default=4, help="independent factorisations per call")
    p.add_argument("--calls", type=int, default=20_000)
    p.add_argument("--feed", type=int, default=100_000, help="elements of the kernel feeding each factorisation")
    p.add_argument("--stall-s", type=float, default=30.0, help="no progress for this long = hung")
    args = p.parse_args(argv)
    cost = args.batch * (args.n**3 // 3)
    print(
        f"jax {jax.__version__}, {len(os.sched_getaffinity(0))} CPUs; {args.branches} x batch {args.batch} "
        f"of {args.n}x{args.n}: batch * floor(n^3/3) = {cost:,} ({'>=' if cost >= 200_000 else '<'} 200,000)",
        flush=True,
    )

    a = jax.random.normal(jax.random.key(0), (args.branches, args.batch, args.n, args.n))
    spd = list(a @ jnp.swapaxes(a, -1, -2) + args.n * jnp.eye(args.n))
    feeds = list(jax.random.normal(jax.random.key(1), (args.branches, args.feed)))
    size = args.batch * args.n * args.n

    @jax.jit
    def call(spd, feeds, c):
        total = 0.0
        for s, x in zip(spd, feeds):  # independent branches: the thunk executor may run them at once
            w = jnp.tanh(x * c)  # big enough for XLA to split over the intra-op pool
            m = s + 1e-6 * jnp.resize(w, size).reshape(s.shape)
            total = total + jnp.linalg.cholesky(m)[:, 0, 0].sum() + jnp.sum(w)
        return total

    done = [0]

    def watchdog():
        last, since = -1, time.monotonic()
        while True:
            time.sleep(1.0)
            if done[0] != last:
                last, since = done[0], time.monotonic()
            elif time.monotonic() - since > args.stall_s:
                print(f"HUNG: no call finished for {args.stall_s:.0f} s after {done[0]} calls", flush=True)
                os._exit(1)

    threading.Thread(target=watchdog, daemon=True).start()
    c = jnp.float32(1.0)
    t0 = time.perf_counter()
    for i in range(args.calls):
        c = jax.block_until_ready(call(spd, feeds, c) * 1e-9 + 1.0)
        done[0] = i + 1
    print(f"finished {args.calls} calls in {time.perf_counter() - t0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
