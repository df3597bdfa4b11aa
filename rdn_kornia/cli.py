"""The ``rdn-kornia`` command: LightningCLI's ``fit`` / ``validate`` / ``test`` / ``predict`` plus our own tools.

Examples:
    rdn-kornia fit --config conf/quickstart.yaml
    rdn-kornia fit --config conf/quickstart.yaml --ckpt_path last          # resume
    rdn-kornia evaluate --dataset builtin --root data/builtin --method rdn --weights W --output out/
    rdn-kornia demo --output matches.png
    rdn-kornia match a.jpg b.jpg --output matches.png
    rdn-kornia extract --image-dir images/ --output features.h5          # hloc layout
    rdn-kornia match-pairs --features features.h5 --pairs pairs.txt --output matches.h5
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from collections.abc import Sequence

import lightning as L
from lightning.pytorch.cli import LightningCLI
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

from .memory import keep_freed_memory
from .training import RDNTraining

__all__ = ["RDNLightningCLI", "main"]

LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")


class RDNLightningCLI(LightningCLI):
    """LightningCLI for :class:`~rdn_kornia.training.RDNTraining` and any ``LightningDataModule`` (by class_path).

    The loss grid is one setting: ``model.loss_stride`` is linked to ``data.init_args.loss_stride``. Without a
    ``trainer.logger`` in the config, metrics go to CSV (and TensorBoard when installed) under
    ``trainer.default_root_dir``, in a new ``version_N`` folder per run.
    """

    def add_arguments_to_parser(self, parser) -> None:
        parser.link_arguments("model.loss_stride", "data.init_args.loss_stride")

    def instantiate_trainer(self, **kwargs) -> L.Trainer:
        config = self.config_init[self.subcommand] if self.subcommand else self.config_init
        trainer_config = config.get("trainer", {})
        if trainer_config.get("logger") in (None, True):
            root = trainer_config.get("default_root_dir") or "."
            loggers = [CSVLogger(root, name="csv")]
            if importlib.util.find_spec("tensorboard") or importlib.util.find_spec("tensorboardX"):
                loggers.append(TensorBoardLogger(root, name="tensorboard"))
            kwargs.setdefault("logger", loggers)
        return super().instantiate_trainer(**kwargs)


def lightning_main(args: Sequence[str]) -> None:
    """Run a LightningCLI subcommand (``fit --config conf/quickstart.yaml`` ...)."""
    RDNLightningCLI(
        RDNTraining,
        L.LightningDataModule,
        subclass_mode_data=True,
        args=list(args),
        save_config_kwargs={"overwrite": False},
        auto_configure_optimizers=False,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """The ``rdn-kornia`` command. It owns its process, so glibc keeps freed memory for reuse throughout
    (:func:`~rdn_kornia.memory.keep_freed_memory`: a training step at mchan 1 is about 20 % faster)."""
    keep_freed_memory()
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in LIGHTNING_COMMANDS:
        lightning_main(argv)
        return 0
    parser = argparse.ArgumentParser(
        prog="rdn-kornia", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    commands = parser.add_subparsers(dest="command", metavar="command")
    for name in LIGHTNING_COMMANDS:
        commands.add_parser(name, help=f"LightningCLI {name} (rdn-kornia {name} --help)")
    from .evaluation.command import add_evaluate_arguments, run_evaluate

    add_evaluate_arguments(
        commands.add_parser("evaluate", help="benchmark a method on HPatches / MegaDepth-1500 / builtin")
    )
    from .apps import add_demo_arguments, add_match_arguments, run_demo, run_match

    add_demo_arguments(commands.add_parser("demo", help="match a built-in photo with a warped copy, save a picture"))
    add_match_arguments(commands.add_parser("match", help="match two images, save a picture of the verified matches"))
    from .export import add_extract_arguments, add_match_pairs_arguments, run_extract, run_match_pairs

    add_extract_arguments(commands.add_parser("extract", help="hloc features.h5 of an image folder (predict, DDP)"))
    add_match_pairs_arguments(commands.add_parser("match-pairs", help="hloc matches.h5 of a pairs file"))
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    commands_run = {
        "evaluate": run_evaluate,
        "demo": run_demo,
        "match": run_match,
        "extract": run_extract,
        "match-pairs": run_match_pairs,
    }
    try:
        return commands_run[args.command](args)
    except (OSError, ValueError) as error:  # bad input: a message that names it, not a traceback
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
