#!/usr/bin/env bash
# The main job on the built-in data: a short fit (a small RDN from scratch on the built-in photos, with its
# validation precision before and after), the built-in benchmark with the weights just trained and with the shipped
# weights beside XFeat, SIFT and dense SIFT (tables printed, plots written), and a demo pair matched and drawn by an
# untrained network, the shipped weights and the short fit.
# Each run writes into its own folder runs/quickstart-<time>/, so nothing of an earlier run is overwritten.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup_env.sh
RUN=runs/quickstart-$(date +%Y%m%d-%H%M%S)
BENCHMARK=data/builtin_benchmark  # written on first use (fixed seed), then reused
rdn-kornia validate --config conf/quickstart.yaml --trainer.default_root_dir "$RUN/start"
rdn-kornia fit --config conf/quickstart.yaml --trainer.default_root_dir "$RUN"
rdn-kornia evaluate --dataset builtin --root "$BENCHMARK" --method rdn \
    --weights "$RUN/checkpoints/last.ckpt" --output "$RUN/benchmark_quickstart"
rdn-kornia evaluate --dataset builtin --root "$BENCHMARK" --method rdn rdn_mnn rdn_refined xfeat kornia_sift grid_densesift \
    --output "$RUN/benchmark_shipped"
# the picture: an untrained network of the fit's width (its start), the short fit, the shipped weights
rdn-kornia demo --random-init 1 --compare "$RUN/checkpoints/last.ckpt" realphoto_wide_m2 --output "$RUN/matches.png"
python - "$RUN" <<'PY'
import csv, glob, sys
run = sys.argv[1]
def last_precision(pattern):
    rows = [row for path in sorted(glob.glob(pattern)) for row in csv.DictReader(open(path)) if row.get("val/precision")]
    return float(rows[-1]["val/precision"]) if rows else float("nan")
print(f"val/precision (built-in validation photos, 3 px): untrained start {last_precision(run + '/start/csv/*/metrics.csv'):.3f}, "
      f"after the short fit {last_precision(run + '/csv/*/metrics.csv'):.3f}")
PY
echo "outputs in $RUN/: benchmark_*/summary.json, */mma.png, */matches.png, benchmark_shipped/comparison.md, matches.png"
