"""Add the matchability head of a frozen-descriptor run to the shipped weights it was trained beside.

    rdn-kornia fit --config conf/rdn_matchability.yaml
    python scripts/add_matchability_head.py runs/rdn_matchability/checkpoints/<best>.ckpt --name realphoto_wide_m2 \
        --recipe "rdn-kornia fit --config conf/rdn_matchability.yaml" --note "what it was chosen on"
    python scripts/calibrate_int8.py data/corpus --weights realphoto_wide_m2   # the digest changed

The checkpoint's FEN and HFFM must equal the shipped weights' exactly (``freeze_descriptor=True``): the descriptors do
not change, only the head is added. The shipped file is rewritten with its own record plus a ``matchability`` entry
(the recipe, the run's steps and time, the ``val/matchability_ap`` of the checkpoint and the ``--note``), and the
record is written again as ``rdn_<name>.json`` beside it. A file that already has a head is refused.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from rdn_kornia.files import atomic_output
from rdn_kornia.weights import PRETRAINED, load_rdn, read_checkpoint, save_rdn, weights_record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="the run's Lightning checkpoint")
    parser.add_argument("--name", choices=sorted(PRETRAINED), required=True, help="the shipped weights to extend")
    parser.add_argument("--recipe", required=True, help="the commands that reproduce the run")
    parser.add_argument("--note", default="", help="what the checkpoint and the head were chosen on")
    args = parser.parse_args()

    shipped, trained = load_rdn(args.name), load_rdn(args.checkpoint)
    if shipped.matchability is not None:
        raise SystemExit(f"the shipped weights {args.name} already have a matchability head")
    if trained.matchability is None:
        raise SystemExit(f"{args.checkpoint} has no matchability head")
    if {key: value for key, value in trained.config.items() if key != "matchability"} != shipped.config:
        raise SystemExit(f"{args.checkpoint} holds {trained.config}, the shipped {args.name} {shipped.config}")
    state = trained.state_dict()
    changed = [key for key, value in shipped.state_dict().items() if not torch.equal(state[key], value)]
    if changed:
        raise SystemExit(f"{args.checkpoint} changed the descriptor ({len(changed)} tensors, e.g. {changed[0]})")

    checkpoint = read_checkpoint(args.checkpoint, "Lightning checkpoint")
    timer = checkpoint.get("callbacks", {}).get("Timer", {}).get("time_elapsed", {})
    callbacks = checkpoint.get("callbacks", {})
    monitor = next((value for key, value in callbacks.items() if "Checkpoint" in key and "monitor" in value), {})
    record = weights_record(args.name)
    record["matchability"] = {
        "recipe": args.recipe,
        "checkpoint": args.checkpoint.name,
        "steps": checkpoint.get("global_step"),
        "train_seconds": round(float(timer.get("train", 0.0)), 1),
        monitor.get("monitor", "score"): None
        if monitor.get("best_model_score") is None
        else float(monitor["best_model_score"]),
        "note": args.note,
    }
    path = save_rdn(trained, PRETRAINED[args.name], record, overwrite=True)
    with atomic_output(path.with_suffix(".json")) as partial:
        partial.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {path} and {path.with_suffix('.json')}")


if __name__ == "__main__":
    main()
