#!/usr/bin/env bash
# The README's test command on a fresh clone, pinned to one CPU core with a CPU hog beside it:
# the check that the suite holds at load (no timing bounds, float tolerances the arithmetic
# justifies). Each run clones the repository's HEAD into a temporary folder, so the checkout
# it runs from is not touched, and prints one line with its outcome and wall time.
#   bash scripts/stress-tests.sh                       # core 0, OMP/MKL/OpenBLAS threads 1
#   CORE=1 THREADS=2 bash scripts/stress-tests.sh      # core 1, 2 threads (oversubscribed)
#   OTHER_CPU=1 bash scripts/stress-tests.sh           # and another CPU's code paths: OpenBLAS's
#       SandyBridge kernels (AVX, no FMA), torch's default (non-AVX) kernels, MKL's compatible
#       mode, numpy without its AVX2/FMA dispatch
#   RUNS=3 bash scripts/stress-tests.sh                # three in a row; stops at the first failure
#   PYTEST_ARGS="-q tests/memory_server/test_deadline.py" bash scripts/stress-tests.sh  # a part only
# Each run takes about 30 min on a 2-core AMD EPYC (setup about 3 min of it). The logs stay in
# the temporary folder named on each line.
set -uo pipefail
cd "$(dirname "$0")/.."
CORE="${CORE:-0}"
THREADS="${THREADS:-1}"
RUNS="${RUNS:-1}"
PYTEST_ARGS="${PYTEST_ARGS:--q -n 2 --durations=10}"  # the README's test command's
head=$(git rev-parse HEAD)
vars=(OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS" OPENBLAS_NUM_THREADS="$THREADS")
if [ "${OTHER_CPU:-0}" = 1 ]; then
    vars+=(OPENBLAS_CORETYPE=SandyBridge ATEN_CPU_CAPABILITY=default MKL_CBWR=COMPATIBLE NPY_DISABLE_CPU_FEATURES=X86_V3)
fi
hog=
trap '[ -n "$hog" ] && kill "$hog" 2>/dev/null' EXIT
for run in $(seq 1 "$RUNS"); do
    dir=$(mktemp -d)
    git clone -q "$PWD" "$dir/repo" && git -C "$dir/repo" checkout -q "$head" || exit 1
    setsid taskset -c "$CORE" python3 -c 'while True: pass' & hog=$!  # its own session: a fixed share of the core
    t0=$SECONDS
    (cd "$dir/repo" && env "${vars[@]}" taskset -c "$CORE" bash -c \
        "bash scripts/setup.sh && .venv/bin/python -m pytest $PYTEST_ARGS") > "$dir/log" 2>&1
    rc=$?
    kill "$hog" 2>/dev/null; hog=
    t=$((SECONDS - t0))
    echo "run $run of $RUNS: rc=$rc in $((t / 60))m$((t % 60))s on core $CORE (${vars[*]}): $(tail -n 1 "$dir/log") [log: $dir/log]"
    [ "$rc" = 0 ] || exit "$rc"
done
