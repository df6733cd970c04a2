#!/usr/bin/env bash
# End-to-end fleet benchmark: one coordinator and WORKERS single-thread workers on this
# machine solve a QOC dataset of M trajectories at K = 30; prints the fleet's rate next
# to the single-thread `worker bench` rate it should approach (WORKERS × that rate).
#
#   cargo build --release -p coordinator -p worker
#   coordinator/bench-e2e.sh [M] [WORKERS]
set -euo pipefail
M=${1:-1000}
WORKERS=${2:-2}
BIN=${BIN:-target/release}
DIR=$(mktemp -d)
HTTP=127.0.0.1:18080
GRPC=127.0.0.1:15051
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$DIR"' EXIT

# The same initial states as the dataset (seed 1), so both rates see the same problems.
"$BIN/worker" bench --objective qoc --n "$M" --seed 1 --nodes 30 --method interior-point --qp structured | tail -1
"$BIN/coordinator" serve --data-dir "$DIR" --http-addr $HTTP --grpc-addr $GRPC --poll-interval-ms 100 2>"$DIR/coordinator.log" &
until curl -sf http://$HTTP/metrics >/dev/null; do sleep 0.1; done
for _ in $(seq "$WORKERS"); do
  "$BIN/worker" --coordinator http://$GRPC --threads 1 2>>"$DIR/workers.log" &
done
sleep 1
ID=$(curl -sf -X POST http://$HTTP/api/v1/datasets -H 'Content-Type: application/json' \
  -d "{\"objective\":\"qoc\",\"trajectories\":$M,\"nodes\":30,\"seed\":1}" | sed -E 's/^\{"id":([0-9]+).*/\1/')
until curl -sf http://$HTTP/api/v1/datasets/"$ID" | grep -q '"state":"completed"'; do sleep 0.5; done
curl -sf http://$HTTP/api/v1/datasets/"$ID" | python3 -c '
import json, sys
d = json.load(sys.stdin); p = d["progress"]
s = (d["finished_at_ms"] - d["created_at_ms"]) / 1000
t, c = p["total"], p["done"]
print(f"fleet: {t} trajectories ({c} converged) in {s:.1f} s = {t / s:.1f} trajectories/s")'
