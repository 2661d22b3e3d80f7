#!/usr/bin/env bash
# A real two-node Ray cluster on this machine (loopback), a tiny `guardrl sweep` across both
# nodes (every stage: collect, nominal, critic, online for 2 seeds, calibrate, evaluate),
# a check that the record shows stages on both nodes, then teardown of exactly the two
# nodes this script started.
#
#   scripts/two_node_sweep.sh [WORK_DIR]          (about a minute on 2 cores)
#
# Needs the cluster extra (pip install -e '.[cluster]'). Environment: BIN (default .venv/bin),
# PORT (the head's GCS port; default a free one), RAY_TEMP_DIR (both nodes' --temp-dir; default
# Ray's /tmp/ray, set it when another Ray instance runs on the machine). Leaves in WORK_DIR (default a new
# /tmp/guardrl-two-node.XXXXXX): runs/ (run folders, runs/pointmaze-medium/logs/ per stage),
# head.log and worker.log (the two `ray start`s), and the record RESULTS_DIR/sweeps/two-node.json
# (RESULTS_DIR defaults to WORK_DIR; RESULTS_DIR=results writes the committed
# results/sweeps/two-node.json).
#
# Teardown never uses `ray stop`, which ends every Ray process on the machine: each node is
# started with `ray start --block`, which stays in the foreground as the parent of its
# node's processes; they die with it (kernel fate sharing), and SIGTERM shuts it down
# cleanly. So ending the two PIDs below ends both nodes and nothing else. On a real cluster
# run the same two `ray start` commands (without --block, or under a service manager) on
# the head and on each worker machine, with --runs-root on storage all of them mount at the
# same path; docs/sweeps.md.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
WORK=${1:-$(mktemp -d /tmp/guardrl-two-node.XXXXXX)}
mkdir -p "$WORK"
WORK=$(cd "$WORK" && pwd)
PORT=${PORT:-$("$BIN/python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}
ADDRESS=127.0.0.1:$PORT
RESULTS_DIR=${RESULTS_DIR:-$WORK}
TEMP=()
if [[ -n "${RAY_TEMP_DIR:-}" ]]; then TEMP=(--temp-dir="$RAY_TEMP_DIR"); fi

PIDS=()
teardown() {
    for pid in "${PIDS[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
    for pid in "${PIDS[@]}"; do wait "$pid" 2>/dev/null || true; done
}
trap teardown EXIT

wait_for_nodes() {  # wait until the cluster at $ADDRESS has $1 live nodes
    "$BIN/python" - "$ADDRESS" "$1" <<'EOF'
import logging
import sys
import time

import ray

address, wanted = sys.argv[1], int(sys.argv[2])
deadline = time.monotonic() + 120
while True:
    alive = 0
    try:
        ray.init(address=address, logging_level=logging.ERROR, log_to_driver=False)
        alive = sum(node["Alive"] for node in ray.nodes())
        ray.shutdown()
    except Exception:  # the head is not up yet
        pass
    if alive >= wanted:
        break
    if time.monotonic() > deadline:
        sys.exit(f"the cluster at {address} has {alive} of {wanted} nodes after 120 s")
    time.sleep(1)
EOF
}

echo "two_node_sweep: head at $ADDRESS, work folder $WORK"
"$BIN/ray" start --head --port="$PORT" --num-cpus=1 --include-dashboard=false --block "${TEMP[@]}" \
    > "$WORK/head.log" 2>&1 &
PIDS+=($!)
# Ray 2.60 authenticates every connection with a token (~/.ray/auth_token, which the head
# writes when there is none); the other node and the drivers must be told to send it.
export RAY_AUTH_MODE=${RAY_AUTH_MODE:-token}
wait_for_nodes 1
"$BIN/ray" start --address="$ADDRESS" --num-cpus=1 --block "${TEMP[@]}" > "$WORK/worker.log" 2>&1 &
PIDS+=($!)
wait_for_nodes 2

OMP_NUM_THREADS=1 "$BIN/guardrl" sweep pointmaze-medium --address "$ADDRESS" \
    --name two-node --runs-root "$WORK/runs" --results-dir "$RESULTS_DIR" --no-progress \
    --seeds 0 1 --online-steps 300 --episodes 1 --methods nominal guardrail \
    --overrides collect.collect.steps=1500 collect.collect.episode_steps=150 \
        nominal.bc.demo_episodes=3 nominal.bc.epochs=2 nominal.eval_episodes=0 \
        critic.critic.steps=50 critic.critic.hidden_dim=32 critic.shuffled_control=false \
        online.online.update_after=100 online.online.batch_size=32 \
        online.online.recovery_pretrain=5 online.online.checkpoint_every=100 \
        online.guard.candidates=16 online.recovery.hidden_dim=16 calibrate.episodes=2

"$BIN/python" - "$RESULTS_DIR/sweeps/two-node.json" <<'EOF'
import json
import sys

record = json.load(open(sys.argv[1]))
used = record["nodes_used"]
assert record["complete"], record["counts"]
assert len(record["ray"]["nodes"]) == 2 and len(used) == 2, f"stages ran on {used}"
for row in record["stages"]:
    print(f"  {row['key']:<48} {row['status']:<8} {row['seconds']:6.1f} s  node "
          f"{row['node_id'][:8]} ({row['node_ip']})")
print(f"two_node_sweep: {len(record['stages'])} stages on {len(used)} nodes in "
      f"{record['wall_seconds']:.1f} s; record {sys.argv[1]}")
EOF
