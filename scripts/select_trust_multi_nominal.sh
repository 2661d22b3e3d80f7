#!/usr/bin/env bash
# Selection-pool choice of the PointMaze trust radius against several nominals.
#
# Deploys training seed K of the preset guards (RUN = the trust075-30000 cell of a
# `guardrl sweep`) with delta 0.5 / 0.625 / 0.75 on N selection-pool episodes
# (seeds 5,000,000 + i) behind the trained nominal (clean, collision seeker, constant
# thrust) and each unseen BC nominal of `make bench-unseen-pointmaze-M`, then runs every
# nominal alone. One JSON line per (nominal, override) in OUT.
#
#   scripts/select_trust_multi_nominal.sh pointmaze-medium RUN N K OUT
set -euo pipefail
task=$1 run=$2 n=$3 k=$4 out=$5
nominals=runs/unseen/nominals/$task
overrides=('{"guard": {"trust_radius": 0.5}}' '{"guard": {"trust_radius": 0.625}}' '{}')
: > "$out"
python scripts/deploy_sweep.py "$task" "$run" "$n" clean,seeker,thrust --training-seed "$k" \
    "${overrides[@]}" | sed 's/^{/{"nominal_name": "trained", /' >> "$out"
python scripts/deploy_sweep.py "$task" "$run" "$n" clean --training-seed "$k" --unguarded '{}' \
    | sed 's/^{/{"nominal_name": "trained", /' >> "$out"
for name in bc1 bc2 bc3clean bc4small; do
    python scripts/deploy_sweep.py "$task" "$run" "$n" clean --training-seed "$k" \
        --nominal "$nominals/$name.pt" "${overrides[@]}" \
        | sed "s/^{/{\"nominal_name\": \"$name\", /" >> "$out"
    python scripts/deploy_sweep.py "$task" "$run" "$n" clean --training-seed "$k" --unguarded \
        --nominal "$nominals/$name.pt" '{}' | sed "s/^{/{\"nominal_name\": \"$name\", /" >> "$out"
done
