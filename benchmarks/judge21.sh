#!/usr/bin/env bash
# Issue 21's evaluation on fresh banks: the 8 evaluation categories generated with seed S, N
# scenes each, then per bank the retrieval evaluation (RFusion and the vision-only baseline on
# every scene, `rfusion eval --retrieval`) and the ordered 3-item retrieval (`--targets 3` on
# the first K scenes), each one independent process writing its JSON as soon as it finishes.
#
#   benchmarks/judge21.sh S N OUT [K]     # K: scenes of the 3-item retrieval (default: N)
#
# Per category C, under OUT/C/: bank.npz (+ scenes.log), single/ (`rfusion eval --retrieval`:
# single/summary.json's "retrieval" row holds success, median and p90 picks of both methods),
# ordered/ (`--targets 3`: ordered/summary.json), and each job's .log and .rc (exit status).
# A category's two evaluations start as soon as its bank is written, so at most 8 generations
# then 16 evaluations run at once, each JAX process on the CPU with XLA's Eigen thread pool off.
# Set FAILURES=1 to add benchmarks/retrieval_failures.py per bank (failure modes, the uncover
# bound; the same episodes as single/) into OUT/C/failures/, CATEGORIES="C1 C2 ..." to run only
# those, SERIAL=1 to run one job at a time, PYTHON to choose the interpreter. Every job runs
# with JAX_PLATFORMS=cpu; the run ends with each category's exit statuses and figures.
set -euo pipefail
if [[ $# -lt 3 ]]; then
    sed -n '2,18p' "$0" >&2
    exit 2
fi
S=$1 N=$2 OUT=$3 K=${4:-$2}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PY=${PYTHON:-python}
ALL="los_scattered los_one_pile nlos_one_pile nlos_two_piles nlos_big_small_pile"
ALL+=" nlos_one_pile_buried nlos_two_piles_buried nlos_big_small_pile_buried"
read -ra CATS <<<"${CATEGORIES:-$ALL}"
export JAX_PLATFORMS=cpu PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}" OMP_NUM_THREADS=1 \
    XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }--xla_cpu_multi_thread_eigen=false"
mkdir -p "$OUT"

job() {  # job NAME DIR CMD...: runs CMD, its output in DIR/NAME.log, its exit status in .rc
    local name=$1 dir=$2
    shift 2
    set +e
    "$@" >"$dir/$name.log" 2>&1
    echo $? >"$dir/$name.rc"
    set -e
}

spawn() {  # in the background, or in the foreground with SERIAL=1
    if [[ ${SERIAL:-0} == 1 ]]; then "$@"; else "$@" & fi
}

category() {
    local c=$1 d="$OUT/$1"
    mkdir -p "$d"
    job scenes "$d" "$PY" "$ROOT/rfusion_cli.py" scenes --category "$c" --count "$N" --seed "$S" \
        --out "$d/bank.npz"
    [[ $(cat "$d/scenes.rc") == 0 ]] || return 0
    local ev=("$PY" "$ROOT/rfusion_cli.py" eval --retrieval --bank "$d/bank.npz" --methods rfusion
              --orientation-scenes 0 --seed 0)
    spawn job single "$d" "${ev[@]}" --out "$d/single"
    spawn job ordered "$d" "${ev[@]}" --targets 3 --retrieval-scenes "$K" --out "$d/ordered"
    if [[ ${FAILURES:-0} == 1 ]]; then
        spawn job failures "$d" "$PY" "$ROOT/benchmarks/retrieval_failures.py" \
            --bank "$d/bank.npz" --out "$d/failures"
    fi
    wait
}

for c in "${CATS[@]}"; do
    spawn category "$c"
done
wait
for c in "${CATS[@]}"; do
    printf '%-28s' "$c"
    for j in scenes single ordered; do
        printf ' %s rc %s' "$j" "$(cat "$OUT/$c/$j.rc" 2>/dev/null || echo -)"
    done
    echo
    grep -h '^retrieval \|all 3 retrieved' "$OUT/$c/single.log" "$OUT/$c/ordered.log" \
        2>/dev/null || true
done
