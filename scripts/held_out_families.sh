#!/usr/bin/env bash
# Issue 14's held-out-family protocol: for each noise family, train the lean network with that
# family left out of the training noise, calibrate it, then score every family against vote.
#   scripts/held_out_families.sh DIR [FAMILY ...]     (default: all seven families)
# Set GNMAP_SHARED_DATA as for the shipped models (their training uses the Karlsruhe patches B and
# D). Each training takes 30-35 minutes on one core of the dev machine (GNMAP_THREADS=1); two runs of
# this script with different families use both cores. The scoring, once every model is in DIR:
#   gnmap bench families --models DIR --out docs/results/families
# (add --family NAME --update to score one model as it finishes).
set -euo pipefail
dir=${1:?usage: scripts/held_out_families.sh DIR [FAMILY ...]}
shift
families=("$@")
if [ ${#families[@]} -eq 0 ]; then
  families=(ghosts misses stretch-misses lateral-offset pose frames confusion)
fi
gnmap=${GNMAP:-.venv/bin/gnmap}
for family in "${families[@]}"; do
  "$gnmap" train --preset default --no-prefect --set stem_stride=4 --set 'cnn_channels=[16,32,64]' \
    --set refine_depth=1 --set decoder_depth=1 --set encoder_depth=2 \
    --set training_noise=families --set held_out_family="$family" --name "gnmap-heldout-$family" --out "$dir"
  "$gnmap" models calibrate "$dir/gnmap-heldout-$family.onnx"
done
