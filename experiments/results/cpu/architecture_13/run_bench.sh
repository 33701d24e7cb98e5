#!/bin/bash
# usage: run_bench.sh TREE OUTDIR
set -x
cd $1
. /work/main/.venv/bin/activate
export PYTHONPATH=$1 JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache_bench_$(basename $2)
mkdir -p $2
python experiments/bench_closed_loop.py --c --c-batches 1,16,256 --c-steps 200 --repeat 3 --out $2/closed_loop > $2/closed_loop.log 2>&1
python experiments/bench_batched.py --batches 1,16,256 --nullspace damped,exact --out $2/batched > $2/batched.log 2>&1
python experiments/bench_latency.py --quick --out $2/latency > $2/latency.log 2>&1
