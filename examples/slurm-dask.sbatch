#!/bin/bash
# One cao-sweep sweep on a Slurm allocation with dask.distributed (docs/SWEEPS.md,
# "Running on a cluster").  The batch step (first node) runs the dask scheduler and the
# cao-sweep parent (the only writer of the results file); `srun` starts one single-threaded
# dask worker per task on every node.  Resumable: submit the same script again after a
# time-out and the finished jobs are skipped.
#
#   sbatch examples/slurm-dask.sbatch sweeps/paper-split-ratio.toml [results/OUT.h5]
#
# Needs, on every node, the same environment with caosweep installed with the dask extra
# (pip install -e '.[dask]' in a virtualenv on the shared filesystem, activated below).
#SBATCH --job-name=cao-sweep
#SBATCH --nodes=4
#SBATCH --ntasks-per-node=32          # one worker per core
#SBATCH --cpus-per-task=1
#SBATCH --mem-per-cpu=2G              # a default-system job peaks at ~0.5 GB
#SBATCH --time=24:00:00
#SBATCH --output=cao-sweep-%j.log

set -uo pipefail
SPEC=${1:-sweeps/default.toml}
OUT=${2:-results/$(basename "$SPEC" .toml).h5}
cd "${SLURM_SUBMIT_DIR:-.}"
source .venv/bin/activate

# one BLAS / numba thread per worker; numba compiles once into a shared folder
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1
export NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR:-$PWD/.cache/numba}
# calibrations are shipped to the workers, phase screens regenerated and cached per node:
# a cache on the shared filesystem (here) is optional, a node-local one works as well
export CAOSWEEP_CACHE=${CAOSWEEP_CACHE:-$PWD/.cache/caosweep}

SCHEDULER_FILE=$PWD/.cache/dask-scheduler-$SLURM_JOB_ID.json
mkdir -p "$(dirname "$SCHEDULER_FILE")"
rm -f "$SCHEDULER_FILE"

WORKERS_PID=
dask scheduler --scheduler-file "$SCHEDULER_FILE" --no-dashboard &
SCHEDULER_PID=$!
trap 'kill $WORKERS_PID $SCHEDULER_PID 2>/dev/null; wait' EXIT
for _ in $(seq 120); do [ -s "$SCHEDULER_FILE" ] && break; sleep 1; done
ADDRESS=$(python -c "import json, sys; print(json.load(open(sys.argv[1]))['address'])" \
          "$SCHEDULER_FILE") || { echo "dask scheduler did not start"; exit 1; }

srun --ntasks="$SLURM_NTASKS" --cpus-per-task=1 \
    dask worker --scheduler-file "$SCHEDULER_FILE" --nthreads 1 --nworkers 1 \
    --no-dashboard --memory-limit 0 --local-directory "${TMPDIR:-/tmp}" &
WORKERS_PID=$!

# waits up to 5 min for the first worker; later ones join while jobs run
cao-sweep run "$SPEC" --out "$OUT" --backend dask --scheduler "$ADDRESS"
STATUS=$?
cao-sweep status "$OUT" || true
exit $STATUS
