#!/usr/bin/env bash
# Training throughput side by side: `trainer bench` and the Keras 3 / JAX reference
# (keras_reference.py) alternated ROUNDS times on the same cores, then the median of each and
# their ratio per network. Run on an otherwise idle machine: both use every core they are given.
#
#   bash trainer/bench/compare.sh            # 3 rounds on cores 0,1
#   ROUNDS=5 CORES=0-3 bash trainer/bench/compare.sh
#
# Needs the Keras venv (see keras_reference.py) at $KERAS_PYTHON (default /tmp/keras-venv) and a
# release trainer at $TRAINER_BIN (default: built here).
set -euo pipefail
cd "$(dirname "$0")/../.."

ROUNDS="${ROUNDS:-3}"
CORES="${CORES:-0,1}"
KERAS_PYTHON="${KERAS_PYTHON:-/tmp/keras-venv/bin/python}"
LARGE_SAMPLES="${LARGE_SAMPLES:-10240}"
if [ -z "${TRAINER_BIN:-}" ]; then
  cargo build --release -p trainer >&2
  TRAINER_BIN="${CARGO_TARGET_DIR:-target}/release/trainer"
fi

out="$(mktemp)"
trap 'rm -f "$out"' EXIT
for round in $(seq "$ROUNDS"); do
  echo "round $round/$ROUNDS (load $(cut -d' ' -f1 /proc/loadavg))" >&2
  taskset -c "$CORES" "$KERAS_PYTHON" trainer/bench/keras_reference.py --large-samples "$LARGE_SAMPLES" 2>/dev/null |
    awk '/^[0-9]+-[0-9]+:/ { sub(":", "", $1); print "keras", $1, $2 }' | tee -a "$out" >&2
  taskset -c "$CORES" "$TRAINER_BIN" bench --large-samples "$LARGE_SAMPLES" 2>/dev/null |
    awk '/^[0-9]+-[0-9]+:/ { sub(":", "", $1); print "trainer", $1, $2 }' | tee -a "$out" >&2
done

median() { sort -n | awk '{ v[NR] = $1 } END { print (NR % 2) ? v[(NR + 1) / 2] : (v[NR / 2] + v[NR / 2 + 1]) / 2 }'; }
printf '%-8s %14s %14s %8s\n' network "trainer (s⁻¹)" "Keras (s⁻¹)" ratio
for net in 100-3 1000-10; do
  ours="$(awk -v n="$net" '$1 == "trainer" && $2 == n { print $3 }' "$out" | median)"
  theirs="$(awk -v n="$net" '$1 == "keras" && $2 == n { print $3 }' "$out" | median)"
  awk -v n="$net" -v a="$ours" -v b="$theirs" 'BEGIN { printf "%-8s %14.0f %14.0f %7.2fx\n", n, a, b, a / b }'
done
