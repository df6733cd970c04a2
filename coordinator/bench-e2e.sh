#!/usr/bin/env bash
# End-to-end fleet benchmark: one coordinator and one worker with THREADS solver threads
# on this machine generate a dataset of M trajectories of OBJECTIVE from the `paper` preset
# (the quadcopter, K = 30). Prints the single-thread `worker bench` rate on the first
# min(M, 2000) of the same initial states, which the fleet should approach THREADS times
# over, then the fleet's wall time and rate from the dataset's own timestamps, and the
# peak RSS (VmHWM) and CPU time of the coordinator and of the worker.
#
#   cargo build --release -p coordinator -p worker
#   coordinator/bench-e2e.sh [M] [OBJECTIVE] [THREADS]      # e.g. 200000 qoc 2
set -euo pipefail
M=${1:-1000}
OBJECTIVE=${2:-qoc}
THREADS=${3:-2}
BIN=${BIN:-target/release}
DIR=$(mktemp -d)
HTTP=127.0.0.1:18080
GRPC=127.0.0.1:15051
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$DIR"' EXIT

# The same initial states as the dataset (seed 1), so both rates see the same problems.
"$BIN/worker" bench --objective "$OBJECTIVE" --n $((M < 2000 ? M : 2000)) --seed 1 --nodes 30 --method interior-point --qp structured | grep "ms per trajectory"
"$BIN/coordinator" serve --data-dir "$DIR" --http-addr $HTTP --grpc-addr $GRPC --poll-interval-ms 100 2>"$DIR/coordinator.log" &
COORDINATOR=$!
until curl -sf http://$HTTP/metrics >/dev/null; do sleep 0.1; done
"$BIN/worker" --coordinator http://$GRPC --threads "$THREADS" 2>>"$DIR/worker.log" &
WORKER=$!
sleep 1
ID=$(curl -sf -X POST http://$HTTP/api/v1/datasets -H 'Content-Type: application/json' \
  -d "{\"preset\":\"paper\",\"objective\":\"$OBJECTIVE\",\"trajectories\":$M}" | sed -E 's/^\{"id":([0-9]+).*/\1/')
until curl -sf http://$HTTP/api/v1/datasets/"$ID" | grep -q '"state":"completed"'; do sleep 2; done
peak() { awk '/VmHWM/ {printf "%.1f MB", $2 / 1024}' "/proc/$1/status"; }
# utime + stime (fields 14 and 15 of /proc/PID/stat, in clock ticks).
cpu() { awk -v hz="$(getconf CLK_TCK)" '{printf "%.1f s", ($14 + $15) / hz}' "/proc/$1/stat"; }
echo "peak RSS: coordinator $(peak $COORDINATOR), worker $(peak $WORKER)"
echo "CPU time: coordinator $(cpu $COORDINATOR), worker $(cpu $WORKER)"
curl -sf http://$HTTP/api/v1/datasets/"$ID" | python3 -c '
import json, sys
d = json.load(sys.stdin); p = d["progress"]
s = (d["finished_at_ms"] - d["created_at_ms"]) / 1000
t, c = p["total"], p["done"]
print(f"fleet: {t} trajectories ({c} converged) in {s:.1f} s = {t / s:.1f} trajectories/s")'
