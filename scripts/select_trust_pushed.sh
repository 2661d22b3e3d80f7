#!/usr/bin/env bash
# Selection-pool pushed episodes (the perturbed protocol's pushes) for the PointMaze trust
# radius: preset guard K deployed with delta 0.5 / 0.625 / 0.75, N selection episodes each,
# the Full row. Two JSON lines per radius in OUT (the perturbed_collisions.py
# output, the radius prepended).
#
#   scripts/select_trust_pushed.sh pointmaze-large RUN N K OUT
set -euo pipefail
task=$1 run=$2 n=$3 k=$4 out=$5
: > "$out"
for r in 0.5 0.625 0.75; do
    python scripts/perturbed_collisions.py "$task" "$run" "$n" --training-seed "$k" \
        --methods guardrail --deploy "{\"guard\": {\"trust_radius\": $r}}" \
        | sed "s/^{/{\"trust_radius\": $r, /" >> "$out"
done
