#!/usr/bin/env bash
# On-policy aggregation against plain imitation at an equal number of solves (issue 28), with
# the project's release binaries: one coordinator, one worker and one trainer on this machine.
#
#   docs/reproduce/aggregation/run.sh PROBLEM OBJECTIVE PLAIN BASE ROUNDS PER_ROUND [PICK] [OUT]
#   e.g. docs/reproduce/aggregation/run.sh quadcopter qoc 2000 1000 5 200 failure
#
# Plain imitation trains one network on PLAIN trajectories; the aggregation sweep starts from
# BASE trajectories of the same seed and adds ROUNDS rounds of PER_ROUND solves picked by PICK
# (BASE + ROUNDS × PER_ROUND = PLAIN). Both train the same network with the same settings and
# are evaluated by the same protocol (Algorithm 1 on the first N test trajectories of their own
# dataset, drawn from the same box; the success test; the stability balls). OUT receives the
# sweeps' views, the rounds, each cell's evaluation, the processes' peak RSS and wall time.
set -euo pipefail
problem=$1 objective=$2 plain=$3 base=$4 rounds=$5 per_round=$6 pick=${7:-failure}
out=${8:-docs/reproduce/aggregation/$problem-$objective-$plain}
bin=${BIN:-${CARGO_TARGET_DIR:-target}/release}
units=${UNITS:-100} layers=${LAYERS:-3} epochs=${EPOCHS:-60} flights=${FLIGHTS:-100} seed=${SEED:-1}
mkdir -p "$out"
work=$(mktemp -d)
trap 'for j in $(jobs -p); do pkill -P "$j" 2>/dev/null; done; kill $(jobs -p) 2>/dev/null; rm -rf "$work"' EXIT

if curl -sf "http://127.0.0.1:18580/api/v1/problems" >/dev/null; then
  echo "a coordinator already answers on 127.0.0.1:18580; stop it first" >&2
  exit 1
fi
/usr/bin/time -v -o "$out/coordinator.time" "$bin/coordinator" serve --data-dir "$work/data" \
  --http-addr 127.0.0.1:18580 --grpc-addr 127.0.0.1:18581 >"$work/coordinator.log" 2>&1 &
coordinator=$!
api=http://127.0.0.1:18580/api/v1
until curl -sf "$api/problems" >/dev/null; do sleep 0.2; done
/usr/bin/time -v -o "$out/worker.time" "$bin/worker" --coordinator http://127.0.0.1:18581 \
  >"$work/worker.log" 2>&1 &
worker=$!
/usr/bin/time -v -o "$out/trainer.time" "$bin/trainer" --coordinator http://127.0.0.1:18581 \
  --cache-dir "$work/cache" >"$work/trainer.log" 2>&1 &
trainer=$!

dataset() {
  curl -sf -X POST "$api/datasets" --json "{\"problem\":\"$problem\",\"objective\":\"$objective\",\"trajectories\":$1,\"seed\":$seed}" | jq .id
}
sweep() {  # name, dataset, aggregation block or empty
  local body="{\"name\":\"$1\",\"datasets\":[$2],\"grid\":{\"units\":[$units],\"layers\":[$layers],\"activations\":[\"relu\"]},
    \"training\":{\"max_epochs\":$epochs,\"learning_rate\":0.001},\"evaluation\":{\"trajectories\":$flights}$3}"
  curl -sf -X POST "$api/sweeps" --json "$body" | jq .id
}
start=$(date +%s)
plain_dataset=$(dataset "$plain")
base_dataset=$(dataset "$base")
plain_sweep=$(sweep plain "$plain_dataset" "")
dagger_sweep=$(sweep "dagger-$pick" "$base_dataset" \
  ",\"aggregation\":{\"rounds\":$rounds,\"solves_per_round\":$per_round,\"pick\":\"$pick\"}")
for s in "$plain_sweep" "$dagger_sweep"; do
  until [ "$(curl -sf "$api/sweeps/$s" | jq -r .state)" = completed ]; do sleep 5; done
done
echo "wall_s $(( $(date +%s) - start ))" >"$out/wall.txt"
curl -sf "$api/sweeps/$plain_sweep" >"$out/plain-sweep.json"
curl -sf "$api/sweeps/$dagger_sweep" >"$out/dagger-sweep.json"
curl -sf "$api/sweeps/$dagger_sweep/rounds" >"$out/rounds.json"
cells=$(curl -sf "$api/sweeps/$dagger_sweep/cells" | jq length)
curl -sf "$api/sweeps/$plain_sweep/cells/0" | jq '{test, evaluation}' >"$out/plain-cell.json"
for ((c = 0; c < cells; c++)); do
  curl -sf "$api/sweeps/$dagger_sweep/cells/$c" | jq '{test, evaluation}' >"$out/dagger-cell-$c.json"
done
curl -sf "$api/datasets" | jq '[.[] | {id, spec, progress: {total: .progress.total, done: .progress.done, failed: .progress.failed}}]' >"$out/datasets.json"
# GNU time ignores SIGINT while it waits, so the signal goes to the process it runs.
pkill -INT -P "$worker" 2>/dev/null || true
pkill -INT -P "$trainer" 2>/dev/null || true
wait "$worker" "$trainer" 2>/dev/null || true
pkill -INT -P "$coordinator" 2>/dev/null || true
wait 2>/dev/null || true
cp "$work/trainer.log" "$out/trainer.log"
echo "done: $out"
