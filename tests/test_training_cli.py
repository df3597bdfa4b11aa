"""``rdn-kornia fit`` / ``validate`` / ``test`` / ``predict``: every config, the shared defaults, DDP, resume, the
no-overwrite rule and crash-safe checkpoints (small sizes throughout)."""

import csv
import importlib
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
import yaml

from rdn_kornia import training
from rdn_kornia.cli import main
from rdn_kornia.geometry import grid_points
from rdn_kornia.training import ADAM, STEP_LR, AtomicCheckpointIO, RDNLightningCLI
from rdn_kornia.weights import load_rdn
from tests.data.conftest import write_plane_scene

CONF = Path(__file__).parents[1] / "conf"
CONFIGS = sorted(CONF.glob("rdn_*.yaml")) + [CONF / "quickstart.yaml"]
TINY = ["--model.mchan=1", "--data.init_args.crop_size=64", "--model.min_correspondences=16"]


def megadepth_scene(root: Path) -> dict:
    """A two-camera D2-Net-layout scene under ``root`` and the MegaDepth data options that point at it."""
    write_plane_scene(root, name="0000")
    (root / "scenes.txt").write_text("0000\n")
    scenes = str(root / "scenes.txt")
    return {"root": str(root), "train_scenes": scenes, "val_scenes": scenes, "min_overlap": 0.0}


def megadepth_fixture(root: Path) -> list[str]:
    """:func:`megadepth_scene` as the arguments that point the MegaDepth config at it."""
    options = {**megadepth_scene(root), "num_workers": 0}
    return [f"--data.init_args.{key}={value}" for key, value in options.items()]


def write_corpus(root: Path) -> Path:
    """A corpus folder ``root`` (``manifest.json`` and images) of 5 train photos and a test photo."""
    from PIL import Image

    images = []
    for index, split in enumerate(["train"] * 5 + ["test"]):
        path = root / "images" / f"p{index}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray((torch.rand(96, 96, 3) * 255).byte().numpy()).save(path)
        images.append({"id": f"p{index}", "path": f"images/p{index}.png", "split": split, "kind": "photo"})
    (root / "manifest.json").write_text(json.dumps({"max_side": 96, "images": images, "duplicates": []}))
    return root


def corpus_fixture(root: Path) -> list[str]:
    """:func:`write_corpus` and the argument that points a config at it."""
    return [f"--data.init_args.image_dir={write_corpus(root)}"]


def mixed_fixture(config: Path, tmp_path: Path) -> Path:
    """``config`` (a mix of rendered scenes and homographies) written again with its sources at the fixtures: the
    mix's sources are one option, which the command line cannot change in part."""
    settings = yaml.safe_load(config.read_text())
    for source in settings["data"]["init_args"]["sources"]:
        if source["class_path"].endswith("MegaDepthDataModule"):
            source["init_args"].update(megadepth_scene(tmp_path / "megadepth"))
        else:
            source["init_args"]["image_dir"] = str(write_corpus(tmp_path / "corpus"))
    path = tmp_path / config.name
    path.write_text(yaml.safe_dump(settings))
    return path


def config_args(config: Path, tmp_path: Path) -> list[str]:
    """The arguments that run ``config`` on the fixture data (the first two are ``--config`` and its path)."""
    if "sources" in yaml.safe_load(config.read_text())["data"]["init_args"]:
        tiny = [arg for arg in TINY if not arg.startswith("--data.")]  # the crop size is the sources' own
        return ["--config", str(mixed_fixture(config, tmp_path)), f"--trainer.default_root_dir={tmp_path / 'run'}",
                *tiny, f"--model.mchan={yaml.safe_load(config.read_text())['model']['mchan']}"]  # fmt: skip
    args = ["--config", str(config), f"--trainer.default_root_dir={tmp_path / 'run'}", *TINY]
    model = yaml.safe_load(config.read_text()).get("model", {})
    if model.get("init_weights"):  # the width of the weights it starts from (or a multiple), not the tiny one
        args.append(f"--model.mchan={model['mchan']}")
    if "megadepth" in config.name:
        args += megadepth_fixture(tmp_path / "megadepth")
    if "realphoto" in config.name:
        args += corpus_fixture(tmp_path / "corpus")
    return args


def quickstart(tmp_path: Path, *extra: str) -> list[str]:
    return [
        "fit",
        "--config",
        str(CONF / "quickstart.yaml"),
        f"--trainer.default_root_dir={tmp_path / 'run'}",
        *TINY,
        "--data.init_args.train_pairs=4",
        "--data.init_args.val_pairs=2",
        *extra,
    ]


def metrics(tmp_path: Path, version: int = 0) -> list[dict[str, str]]:
    with open(tmp_path / "run" / "csv" / f"version_{version}" / "metrics.csv") as file:
        return list(csv.DictReader(file))


def test_configs_share_the_cli_defaults_and_change_only_what_differs(tmp_path):
    """Without an optimizer or scheduler in the YAML the model gets Adam at 1e-3 and StepLR(10, 0.5), and an option
    on the command line changes only what it names; checkpoints keep ``last.ckpt`` and the best ``val/precision``."""
    builtin = RDNLightningCLI(args=config_args(CONF / "rdn_builtin.yaml", tmp_path), run=False)
    assert builtin.model.hparams.optimizer["class_path"] == ADAM["class_path"]
    assert builtin.model.hparams.optimizer["init_args"]["lr"] == ADAM["init_args"]["lr"]
    schedule = builtin.model.hparams.lr_scheduler
    assert schedule["class_path"] == STEP_LR["class_path"]
    assert {key: schedule["init_args"][key] for key in STEP_LR["init_args"]} == STEP_LR["init_args"]
    quick = RDNLightningCLI(args=quickstart(tmp_path, "--optimizer=SGD", "--optimizer.lr=0.1")[1:], run=False)
    assert quick.model.hparams.optimizer["class_path"] == "torch.optim.SGD"
    assert quick.model.hparams.optimizer["init_args"]["lr"] == 0.1
    assert {key: quick.model.hparams.lr_scheduler["init_args"][key] for key in STEP_LR["init_args"]} == STEP_LR[
        "init_args"
    ]
    assert quick.model.hparams.loss_stride == quick.datamodule.hparams.loss_stride
    checkpoint = quick.trainer.checkpoint_callback
    assert checkpoint.save_last is True and checkpoint.monitor == "val/precision" and checkpoint.mode == "max"
    assert isinstance(quick.trainer.strategy.checkpoint_io, AtomicCheckpointIO)


def recorded_runs(monkeypatch) -> list[RDNLightningCLI]:
    """The CLI objects that ``main`` builds from now on, so a test can look at what a run instantiated."""
    runs = []

    class Recorded(RDNLightningCLI):
        def __init__(self, *args, **kwargs) -> None:
            runs.append(self)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(training, "RDNLightningCLI", Recorded)
    return runs


def settings_of(config: Path, args: list[str]) -> dict:
    """``config``'s YAML with the ``--group.key=value`` options of ``args`` written in (values read as YAML)."""
    settings = yaml.safe_load(config.read_text())
    for arg in args:
        if arg.startswith("--") and "=" in arg:
            *groups, key = arg[2:].split("=", 1)[0].split(".")
            target = settings
            for group in groups:
                target = target.setdefault(group, {})
            target[key] = yaml.safe_load(arg.split("=", 1)[1])
    return settings


def check_settings_land(cli: RDNLightningCLI, settings: dict, name: str) -> None:
    """Every ``model``, ``data``, ``optimizer`` and ``lr_scheduler`` setting, and the trainer's epochs and logging
    interval, reach the objects that ``cli`` built: the hyperparameters, the network and the data module."""
    model, data = settings.get("model", {}), settings["data"]
    for key, value in model.items():
        assert cli.model.hparams[key] == value, f"{name}: model.{key}"
    network = {"mchan": model.get("mchan", 4), "pool_sizes": list(model.get("pool_sizes", (64, 32, 16, 8)))}
    network |= {"lattice": model.get("lattice", False), "fusion_dim": model.get("fusion_dim", 128)}
    network |= {"matchability": True} if model.get("matchability") else {}
    assert cli.model.rdn.config == network, name
    frozen = [not p.requires_grad for p in cli.model.rdn.fen.parameters()]
    frozen_fen = model.get("freeze_fen") or model.get("freeze_descriptor")
    assert all(frozen) if frozen_fen else not any(frozen), f"{name}: model.freeze_fen / freeze_descriptor"
    if model.get("freeze_descriptor"):
        assert not any(p.requires_grad for p in cli.model.rdn.hffm.parameters()), f"{name}: model.freeze_descriptor"
        assert all(p.requires_grad for p in cli.model.rdn.matchability.parameters()), f"{name}: the head trains"
    module, data_class = data["class_path"].rsplit(".", 1)
    assert type(cli.datamodule) is getattr(importlib.import_module(module), data_class), name
    for key, value in data["init_args"].items():
        assert cli.datamodule.hparams[key] == value, f"{name}: data.init_args.{key}"
    cli.datamodule.setup("fit")
    sources = data["init_args"].get("sources", [data])
    crop = sources[0]["init_args"]["crop_size"]
    assert cli.datamodule.val_set[0]["image0"].shape == (3, crop, crop), f"{name}: data.init_args.crop_size"
    for source, dataset in zip(sources, getattr(cli.datamodule.val_set, "datasets", [cli.datamodule.val_set])):
        kind = source["class_path"].rsplit(".", 1)[-1].replace("DataModule", "PairDataset")
        assert type(dataset).__name__ == kind, f"{name}: {kind}"
    for group in ("optimizer", "lr_scheduler"):
        for key, value in settings.get(group, {}).get("init_args", {}).items():
            assert cli.model.hparams[group]["init_args"][key] == value, f"{name}: {group}.{key}"
    if not settings["trainer"].get("fast_dev_run"):  # which sets its own epochs and logging
        for key in ("max_epochs", "log_every_n_steps"):
            if key in settings["trainer"]:
                assert getattr(cli.trainer, key) == settings["trainer"][key], f"{name}: trainer.{key}"


@pytest.mark.slow
@pytest.mark.parametrize("config", CONFIGS, ids=lambda path: path.stem)
def test_every_config_runs_fast_dev_run(config, tmp_path, monkeypatch):
    """The config's settings land in the model, the network, the data module and the trainer, at its own sizes and
    in the tiny run (there with the tiny sizes and the fixture data); that run trains and validates one batch each,
    with finite losses."""
    args = [*config_args(config, tmp_path), "--trainer.fast_dev_run=true"]
    at_its_sizes = [arg for arg in args if arg not in TINY and "fast_dev_run" not in arg]  # fixture data only
    config = Path(args[1])
    settings = settings_of(config, at_its_sizes)
    untrained = RDNLightningCLI(args=at_its_sizes, run=False)
    check_settings_land(untrained, settings, config.name)
    if settings["model"].get("init_weights"):  # HFFM starts from the weights (FEN too, or widened from them)
        weights, network = load_rdn(settings["model"]["init_weights"]), untrained.model.rdn
        start, state = weights.state_dict(), network.state_dict()
        # a fusion of another width starts afresh; the branches still start from the weights
        fresh = ("fen.", "hffm.fusion.") if weights.fusion_dim != network.fusion_dim else ("fen.",)
        fresh += () if network.matchability is not None else ("matchability.",)  # a head they hold is dropped
        hffm = [key for key in start if not key.startswith(fresh)]
        assert hffm and all(torch.equal(state[key], start[key]) for key in hffm), config.name
    runs = recorded_runs(monkeypatch)
    assert main(["fit", *args]) == 0
    (run,) = runs
    check_settings_land(run, settings_of(config, args), config.name)
    assert run.trainer.global_step == 1
    logged = run.trainer.callback_metrics
    assert {"train/loss", "val/loss", "val/precision"} <= set(logged), sorted(logged)
    assert all(math.isfinite(float(logged[name])) and float(logged[name]) > 0 for name in ("train/loss", "val/loss"))


@pytest.mark.slow
@pytest.mark.parametrize("command", ["validate", "test", "predict"])
def test_other_lightning_commands_run_from_a_config(command, tmp_path):
    assert main([command, *quickstart(tmp_path)[1:], "--trainer.fast_dev_run=true"]) == 0


def validation_precision(cli: RDNLightningCLI, checkpoint: Path, threshold: float) -> float:
    """``val/precision`` recomputed by hand from ``checkpoint``'s weights: the dense descriptors read at the anchors
    and at image 1's loss grid, mutual nearest neighbours over all anchors, then per pair the fraction of the
    matches of anchors with a ground truth within ``threshold`` pixels of it (0 without any), averaged."""
    model, data = cli.model, cli.datamodule
    model.load_state_dict(torch.load(checkpoint, weights_only=True)["state_dict"])
    model.eval()
    data.setup("validate")
    precisions = []
    with torch.no_grad():
        for batch in data.val_dataloader():
            dense = model(torch.cat([batch["image0"], batch["image1"]])).chunk(2)
            grid = grid_points(*batch["image1"].shape[-2:], model.hparams.loss_stride)
            for b, (points0, points1, valid) in enumerate(zip(batch["points0"], batch["points1"], batch["valid"])):
                anchors = dense[0][b][:, points0[:, 1].long(), points0[:, 0].long()].T
                similarity = anchors @ dense[1][b][:, grid[:, 1].long(), grid[:, 0].long()]
                nearest, back = similarity.argmax(1), similarity.argmax(0)
                kept = (back[nearest] == torch.arange(len(anchors))) & valid
                errors = (grid[nearest[kept]] - points1[kept]).norm(dim=-1)
                precisions.append(float((errors <= threshold).double().mean()) if kept.any() else 0.0)
    return sum(precisions) / len(precisions)


@pytest.mark.slow
def test_fit_with_another_threshold_and_schedule_from_the_command_line(tmp_path):
    """``val/precision`` is the matching precision at the threshold asked for, the best checkpoint follows it, and
    the learning rate follows ``lr_scheduler``."""
    main(
        quickstart(
            tmp_path,
            "--trainer.max_epochs=2",
            "--model.precision_threshold=5",
            "--lr_scheduler.step_size=1",
            "--lr_scheduler.gamma=0.1",
        )
    )
    rows = metrics(tmp_path)
    assert [float(r["lr-Adam"]) for r in rows if r.get("lr-Adam")] == pytest.approx([1e-3, 1e-4])
    logged = [float(r["val/precision"]) for r in rows if r.get("val/precision")]
    checkpoints = tmp_path / "run" / "checkpoints"
    cli = RDNLightningCLI(args=quickstart(tmp_path / "again")[1:], run=False)
    at_5, at_3 = (validation_precision(cli, checkpoints / "last.ckpt", threshold) for threshold in (5.0, 3.0))
    assert len(logged) == 2 and logged[-1] == pytest.approx(at_5, abs=1e-9)  # last.ckpt holds the last epoch's weights
    assert at_5 > at_3 + 0.01  # so the default threshold would have logged another number
    best = logged.index(max(logged))  # 2 steps an epoch; the first of equal scores stays the best
    names = sorted(p.name for p in checkpoints.iterdir())
    assert names == sorted(["last.ckpt", f"epoch={best}-step={2 * best + 2}.ckpt"])
    assert torch.load(checkpoints / "last.ckpt", weights_only=True)["hyper_parameters"][
        "precision_threshold"
    ] == pytest.approx(5.0)


def test_last_checkpoint_is_the_latest_state_even_when_not_the_best(tmp_path):
    """At a threshold no match meets, val/precision stays 0: only the first epoch is a best, last.ckpt moves on."""
    main(quickstart(tmp_path, "--trainer.max_epochs=3", "--model.precision_threshold=1e-6"))
    assert {float(r["val/precision"]) for r in metrics(tmp_path) if r.get("val/precision")} == {0.0}
    checkpoints = tmp_path / "run" / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir()) == ["epoch=0-step=2.ckpt", "last.ckpt"]
    assert torch.load(checkpoints / "last.ckpt", weights_only=True)["global_step"] == 6


@pytest.mark.slow
def test_resume_from_last_continues_the_step_count(tmp_path):
    main(quickstart(tmp_path, "--trainer.max_epochs=1"))
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    first = torch.load(last, weights_only=True)
    assert first["global_step"] == 2 and first["epoch"] == 0
    main(quickstart(tmp_path, "--trainer.max_epochs=2", "--ckpt_path=last"))
    second = torch.load(last, weights_only=True)
    assert second["global_step"] == 4 and second["epoch"] == 1
    assert second["optimizer_states"][0]["state"]  # Adam moments carried over
    assert second["lr_schedulers"][0]["last_epoch"] == 2
    # each run logs into its own folder
    assert sorted(p.name for p in (tmp_path / "run" / "csv").iterdir()) == ["version_0", "version_1"]


@pytest.mark.slow
def test_new_run_refuses_to_overwrite_checkpoints(tmp_path, capsys):
    main(quickstart(tmp_path, "--trainer.max_epochs=1"))
    before = (tmp_path / "run" / "checkpoints" / "last.ckpt").read_bytes()
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        main(quickstart(tmp_path, "--trainer.max_epochs=1"))
    error = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and error.startswith("error: ") and "earlier run" in error and "\n" not in error
    assert (tmp_path / "run" / "checkpoints" / "last.ckpt").read_bytes() == before


@pytest.mark.slow
def test_two_process_ddp_fit(tmp_path):
    args = quickstart(
        tmp_path, "--trainer.max_epochs=1", "--trainer.strategy=ddp", "--trainer.devices=2", "--trainer.accelerator=cpu"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-m", "rdn_kornia.cli", *args], capture_output=True, text=True, timeout=300, env=env
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "args parameter" not in result.stderr  # LightningCLI's warning about args and sys.argv is silenced
    checkpoint = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=True)
    assert checkpoint["global_step"] == 1  # 4 pairs, batch 2, split over 2 processes


def test_a_failed_checkpoint_write_leaves_the_previous_one_whole(tmp_path, monkeypatch):
    io, path = AtomicCheckpointIO(), tmp_path / "last.ckpt"
    io.save_checkpoint({"global_step": 1}, path)

    def torch_save_that_fails_halfway(obj, file):
        Path(file).write_bytes(b"PK\x03\x04 half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", torch_save_that_fails_halfway)
    with pytest.raises(OSError, match="disk full"):
        io.save_checkpoint({"global_step": 2}, path)
    assert torch.load(path, weights_only=True) == {"global_step": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]  # no partial file left


KILLED_WRITER = """
import os, signal, sys, torch
from rdn_kornia.training import AtomicCheckpointIO

io, path = AtomicCheckpointIO(), sys.argv[1]
io.save_checkpoint({"global_step": 1, "weights": torch.ones(1000)}, path)
real_save = torch.save

def save_then_die(obj, file):
    real_save(obj, file)
    with open(file, "r+b") as handle:  # as if the process died half-way through the write
        handle.truncate(os.path.getsize(file) // 2)
    os.kill(os.getpid(), signal.SIGKILL)

torch.save = save_then_die
io.save_checkpoint({"global_step": 2, "weights": torch.zeros(1000)}, path)
"""


@pytest.mark.slow
def test_sigkill_while_writing_last_ckpt_leaves_the_previous_one_readable(tmp_path):
    path = tmp_path / "last.ckpt"
    result = subprocess.run([sys.executable, "-c", textwrap.dedent(KILLED_WRITER), str(path)], timeout=120)
    assert result.returncode == -signal.SIGKILL
    checkpoint = torch.load(path, weights_only=True)
    assert checkpoint["global_step"] == 1 and torch.equal(checkpoint["weights"], torch.ones(1000))


@pytest.mark.parametrize("mixed", [False, True], ids=["homography", "mix"])
def test_a_crop_smaller_than_the_largest_pooling_cell_is_refused(tmp_path, capsys, mixed):
    """Also for a mix, whose crop size is its sources' (one line, exit 2, before any step)."""
    if mixed:
        sources = [{"class_path": "rdn_kornia.data.HomographyDataModule", "init_args": {"crop_size": 32}}]
        data = [
            f"--data={json.dumps({'class_path': 'rdn_kornia.data.MixedDataModule', 'init_args': {'sources': sources}})}"
        ]
    else:
        data = ["--data.init_args.crop_size=32"]
    with pytest.raises(SystemExit) as exit_info:
        main([*quickstart(tmp_path), *data])
    error = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and "crop_size 32 is smaller than the largest pooling cell" in error, error
