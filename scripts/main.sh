#!/usr/bin/env bash
# The main job on the built-in data: train briefly, then match a demo pair and save a picture.
# Each run writes into its own folder runs/quickstart-<time>/, so nothing of an earlier run is overwritten.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup_env.sh
RUN=runs/quickstart-$(date +%Y%m%d-%H%M%S)
rdn-kornia fit --config conf/quickstart.yaml --trainer.default_root_dir "$RUN"
rdn-kornia demo --weights "$RUN/checkpoints/last.ckpt" --output "$RUN/matches.png"
echo "outputs in $RUN/"
