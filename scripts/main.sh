#!/usr/bin/env bash
# The main job on the built-in data: a short fit, then the built-in benchmark with the weights just trained and with
# the shipped weights beside XFeat, SIFT and dense SIFT (tables printed, plots written), and a demo pair matched and
# drawn with the shipped weights and with the short fit's.
# Each run writes into its own folder runs/quickstart-<time>/, so nothing of an earlier run is overwritten.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup_env.sh
RUN=runs/quickstart-$(date +%Y%m%d-%H%M%S)
BENCHMARK=data/builtin_benchmark  # written on first use (fixed seed), then reused
rdn-kornia fit --config conf/quickstart.yaml --trainer.default_root_dir "$RUN"
rdn-kornia evaluate --dataset builtin --root "$BENCHMARK" --method rdn \
    --weights "$RUN/checkpoints/last.ckpt" --output "$RUN/benchmark_quickstart"
rdn-kornia evaluate --dataset builtin --root "$BENCHMARK" --method rdn rdn_mnn rdn_refined xfeat kornia_sift grid_densesift \
    --output "$RUN/benchmark_shipped"
# the first picture: the shipped weights on top, what the short fit above gives below
rdn-kornia demo --compare "$RUN/checkpoints/last.ckpt" --output "$RUN/matches.png"
echo "outputs in $RUN/: benchmark_*/summary.json, */mma.png, */matches.png, benchmark_shipped/comparison.md, matches.png"
