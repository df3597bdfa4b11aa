"""Bad input to ``rdn-kornia fit``: one line ``error: ...`` naming the option or file, exit status 2, no traceback."""

import logging
import sys
from pathlib import Path

import pytest
import torch
from PIL import Image

from rdn_kornia.cli import main

CONF = Path(__file__).parents[2] / "conf"


@pytest.fixture(autouse=True)
def _lightning_logs_to_this_stderr(monkeypatch) -> None:
    """Lightning's log handlers keep the stderr of the test that imported it; point them at this test's."""
    for name in [name for name in logging.root.manager.loggerDict if name.split(".")[0] == "lightning"]:
        for handler in logging.getLogger(name).handlers:
            if isinstance(handler, logging.StreamHandler):
                monkeypatch.setattr(handler, "stream", sys.stderr)


def fit(tmp_path: Path, *extra: str) -> list[str]:
    """A tiny quickstart fit into ``tmp_path / 'run'`` (each case below fails before the first step)."""
    return [
        "fit", "--config", str(CONF / "quickstart.yaml"), f"--trainer.default_root_dir={tmp_path / 'run'}",
        "--model.mchan=1", "--data.init_args.crop_size=64", "--data.init_args.train_pairs=2",
        "--data.init_args.val_pairs=1", *extra,
    ]  # fmt: skip


def folder(tmp_path: Path, files: dict[str, bytes | None]) -> str:
    """A folder of ``name: bytes`` files (``None``: a real 80 x 80 PNG)."""
    root = tmp_path / "photos"
    root.mkdir()
    for name, content in files.items():
        if content is None:
            Image.new("RGB", (80, 80), (120, 30, 200)).save(root / name)
        else:
            (root / name).write_bytes(content)
    return f"--data.init_args.image_dir={root}"


def checkpoint(tmp_path: Path, content: bytes | dict) -> str:
    path = tmp_path / "given.ckpt"
    if isinstance(content, dict):
        torch.save(content, path)
    else:
        path.write_bytes(content)
    return f"--ckpt_path={path}"


CASES = {
    "lr_zero": (lambda tmp: ["--optimizer.lr=0"], ["lr", "> 0"]),
    "lr_negative": (lambda tmp: ["--optimizer.lr=-0.001"], ["lr"]),
    "step_size_zero": (lambda tmp: ["--lr_scheduler.step_size=0"], ["step_size"]),
    "mchan_zero": (lambda tmp: ["--model.mchan=0"], ["mchan"]),
    "margin_zero": (lambda tmp: ["--model.margin=0"], ["margin"]),
    "threshold_negative": (lambda tmp: ["--model.precision_threshold=-1"], ["precision_threshold"]),
    "batch_size_zero": (lambda tmp: ["--data.init_args.batch_size=0"], ["batch_size"]),
    "crop_below_cells": (lambda tmp: ["--data.init_args.crop_size=32"], ["crop_size", "pool_sizes"]),
    "missing_folder": (lambda tmp: [f"--data.init_args.image_dir={tmp / 'nowhere'}"], ["nowhere"]),
    "empty_folder": (lambda tmp: [folder(tmp, {})], ["no images", "photos"]),
    "imageless_folder": (lambda tmp: [folder(tmp, {"notes.txt": b"text"})], ["no images", "photos"]),
    "one_image": (lambda tmp: [folder(tmp, {"a.png": None})], ["photos", "at least 2"]),
    "unreadable_image": (lambda tmp: [folder(tmp, {"a.png": None, "broken.png": b"\x00" * 64})], ["broken.png"]),
    "missing_ckpt": (lambda tmp: [f"--ckpt_path={tmp / 'missing.ckpt'}"], ["missing.ckpt"]),
    "empty_ckpt": (lambda tmp: [checkpoint(tmp, b"")], ["given.ckpt", "empty"]),
    "random_ckpt": (lambda tmp: [checkpoint(tmp, bytes(range(256)) * 8)], ["given.ckpt"]),
    "truncated_ckpt": (lambda tmp: [checkpoint(tmp, b"PK\x03\x04" + b"\x00" * 100)], ["given.ckpt"]),
    "not_a_fit_ckpt": (lambda tmp: [checkpoint(tmp, {"state_dict": {}})], ["given.ckpt", "Lightning"]),
    "nothing_to_resume": (lambda tmp: ["--ckpt_path=last"], ["--ckpt_path last", "checkpoints"]),
    # the model has no lr; an abbreviation must not turn it into --model.lr_scheduler
    "model_lr_unknown": (lambda tmp: ["--model.lr=-1e-3"], ["unrecognized", "--model.lr=-1e-3", "--help"]),
    "option_prefix": (lambda tmp: ["--model.pool=8"], ["unrecognized", "--model.pool=8"]),
    "option_type": (lambda tmp: ["--model.mchan=wide"], ["model.mchan", "wide"]),
}


@pytest.mark.parametrize("case", CASES)
def test_bad_fit_input_is_one_line_naming_it(case, tmp_path, capsys):
    extra, named = CASES[case]
    with pytest.raises(SystemExit) as exit_info:
        main(fit(tmp_path, *extra(tmp_path)))
    stderr = capsys.readouterr().err  # Lightning's own INFO lines ("Seed set to 0") may come first
    error = stderr.strip().splitlines()[-1]
    assert exit_info.value.code == 2
    assert error.startswith("error: ") and stderr.count("error: ") == 1, stderr
    assert all(word in error for word in named), error
    assert "weights_only=False" not in stderr and "Traceback" not in stderr and "usage:" not in stderr
    assert not (tmp_path / "run" / "checkpoints").exists()  # nothing ran
