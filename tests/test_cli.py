"""``rdn-kornia fit`` from every config, DDP, resume, and the no-overwrite rule (small sizes throughout)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from rdn_kornia.cli import RDNLightningCLI, main
from rdn_kornia.training import RDNTraining
from tests.data.conftest import write_plane_scene

CONF = Path(__file__).parents[1] / "conf"
CONFIGS = sorted(CONF.glob("rdn_*.yaml")) + [CONF / "quickstart.yaml"]
TINY = ["--model.mchan=1", "--data.init_args.crop_size=64", "--model.min_correspondences=16"]


def megadepth_fixture(root: Path) -> list[str]:
    """A two-camera D2-Net-layout scene under ``root`` and the arguments that point the MegaDepth config at it."""
    write_plane_scene(root, name="0000")
    (root / "scenes.txt").write_text("0000\n")
    return [
        f"--data.init_args.root={root}",
        f"--data.init_args.train_scenes={root / 'scenes.txt'}",
        f"--data.init_args.val_scenes={root / 'scenes.txt'}",
        "--data.init_args.num_workers=0",
        "--data.init_args.min_overlap=0.0",
    ]


def config_args(config: Path, tmp_path: Path) -> list[str]:
    args = ["--config", str(config), f"--trainer.default_root_dir={tmp_path / 'run'}", *TINY]
    if "megadepth" in config.name:
        args += megadepth_fixture(tmp_path / "megadepth")
    return args


@pytest.mark.parametrize("config", CONFIGS, ids=lambda path: path.stem)
def test_every_config_instantiates_and_runs_fast_dev_run(config, tmp_path):
    cli = RDNLightningCLI(RDNTraining, subclass_mode_data=True, args=config_args(config, tmp_path), run=False)
    assert cli.model.hparams.loss_stride == cli.datamodule.hparams.loss_stride
    main(["fit", *config_args(config, tmp_path), "--trainer.fast_dev_run=true"])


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


@pytest.mark.parametrize("command", ["validate", "test", "predict"])
def test_other_lightning_commands_run_from_a_config(command, tmp_path):
    args = quickstart(tmp_path)[1:]
    main([command, *args, "--trainer.fast_dev_run=true"])


def test_resume_from_last_continues_the_step_count(tmp_path):
    main(quickstart(tmp_path, "--trainer.max_epochs=1"))
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    first = torch.load(last, weights_only=False)
    assert first["global_step"] == 2 and first["epoch"] == 0
    main(quickstart(tmp_path, "--trainer.max_epochs=2", "--ckpt_path=last"))
    second = torch.load(last, weights_only=False)
    assert second["global_step"] == 4 and second["epoch"] == 1
    assert second["optimizer_states"][0]["state"]  # Adam moments carried over
    assert second["lr_schedulers"][0]["last_epoch"] == 2
    # each run logs into its own folder
    assert sorted(p.name for p in (tmp_path / "run" / "csv").iterdir()) == ["version_0", "version_1"]


def test_new_run_refuses_to_overwrite_checkpoints(tmp_path):
    main(quickstart(tmp_path, "--trainer.max_epochs=1"))
    before = (tmp_path / "run" / "checkpoints" / "last.ckpt").read_bytes()
    with pytest.raises(FileExistsError, match="earlier run"):
        main(quickstart(tmp_path, "--trainer.max_epochs=1"))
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
    checkpoint = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=False)
    assert checkpoint["global_step"] == 1  # 4 pairs, batch 2, split over 2 processes


def test_demo_writes_a_picture_and_never_overwrites(tmp_path, capsys):
    output = tmp_path / "matches.png"
    assert main(["demo", "--crop-size", "96", "--output", str(output)]) == 0
    assert output.stat().st_size > 1000 and "matches" in capsys.readouterr().out
    before = output.read_bytes()
    assert main(["demo", "--crop-size", "96", "--output", str(output)]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err and output.read_bytes() == before


def test_match_two_files(tmp_path, photo, capsys):
    from PIL import Image

    for name, crop in (("a.png", photo[0, :, 100:260, 100:300]), ("b.png", photo[0, :, 108:268, 116:316])):
        Image.fromarray((crop.permute(1, 2, 0).numpy() * 255).astype("uint8")).save(tmp_path / name)
    output = tmp_path / "m.png"
    assert main(["match", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--output", str(output)]) == 0
    assert output.is_file()
    missing = tmp_path / "missing.png"
    assert main(["match", str(missing), str(tmp_path / "b.png"), "--output", str(tmp_path / "x.png")]) == 2
    assert str(missing) in capsys.readouterr().err


def test_configs_are_valid_yaml_with_checkpointing():
    for config in CONFIGS:
        trainer = yaml.safe_load(config.read_text())["trainer"]
        checkpoint = next(c for c in trainer["callbacks"] if c["class_path"].endswith("RunCheckpoint"))
        assert checkpoint["init_args"]["save_last"] is True
