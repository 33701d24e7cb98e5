#!/bin/bash
# alternate before/after C closed-loop benchmarks: alt.sh ROUNDS OUTDIR
. /work/main/.venv/bin/activate
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
for r in $(seq 1 $1); do
  for t in before after; do
    (cd ${TREES:-/tmp/cl}/$t/experiments && PYTHONPATH=${TREES:-/tmp/cl}/$t python bench_closed_loop.py --c --c-batches 1,16,256 --c-steps 200 --repeat 3 --out $2/${t}_r$r > $2/${t}_r$r.log 2>&1)
    echo "$t r$r done $(date +%T)"
  done
done
