"""``rdn-kornia fit`` stopped by a real SIGTERM or SIGINT: it saves ``last.ckpt`` at the step it reached, exits with
128 + the signal's number, and ``--ckpt_path`` resumes from that step."""

import csv
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from rdn_kornia.cli import main

CONF = Path(__file__).parents[2] / "conf"
STEPS_PER_EPOCH = 12  # 24 training pairs, batch 2


def fit_args(root: Path, *extra: str) -> list[str]:
    """A tiny quickstart fit into ``root``, its progress bar refreshed at every step."""
    return [
        "fit", "--config", str(CONF / "quickstart.yaml"), f"--trainer.default_root_dir={root}", "--model.mchan=1",
        "--data.init_args.crop_size=64", "--model.min_correspondences=16",
        f"--data.init_args.train_pairs={2 * STEPS_PER_EPOCH}", "--data.init_args.val_pairs=2",
        "--trainer.log_every_n_steps=1", *extra,
    ]  # fmt: skip


def signal_mid_epoch(root: Path, signum: int, epoch: int = 1, after: int = 3) -> tuple[int, int, str]:
    """Run ``rdn-kornia fit`` in a child process and send it ``signum`` once its progress bar shows ``after``
    batches of ``epoch`` done: its exit status, the last step the bar showed before the signal, and its output."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "rdn_kornia.cli", *fit_args(root, "--trainer.max_epochs=3")],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        # a background job (nohup, &) ignores SIGINT, and a child inherits that: the child acts as a foreground run
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    output = bytearray()

    def read() -> None:
        while chunk := os.read(proc.stdout.fileno(), 65536):
            output.extend(chunk)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    progress = re.compile(rb"Epoch %d:[^\r\n|]*\|[^|]*\| (\d+)/" % epoch)
    shown, deadline = 0, time.monotonic() + 300
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            shown = max((int(match.group(1)) for match in progress.finditer(output)), default=0)
            if shown >= after:
                proc.send_signal(signum)
                break
            time.sleep(0.05)
        assert shown >= after, f"training never reached epoch {epoch}, batch {after}:\n{output.decode()[-3000:]}"
        status = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=10)
    return status, epoch * STEPS_PER_EPOCH + shown, output.decode(errors="replace")


def logged_steps(root: Path, version: int) -> list[int]:
    with open(root / "csv" / f"version_{version}" / "metrics.csv") as file:
        return sorted({int(row["step"]) for row in csv.DictReader(file) if row.get("train/loss")})


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=lambda signum: signum.name)
def test_a_signal_saves_the_step_reached_exits_non_zero_and_resumes(tmp_path, signum):
    root = tmp_path / "run"
    status, shown, output = signal_mid_epoch(root, signum)
    assert status == 128 + signum, output[-3000:]
    checkpoints = root / "checkpoints"
    periodic = torch.load(checkpoints / f"epoch=0-step={STEPS_PER_EPOCH}.ckpt", weights_only=True)
    at_signal = checkpoints / "last.ckpt"
    saved = torch.load(at_signal, weights_only=True)
    assert periodic["global_step"] == STEPS_PER_EPOCH
    # not the periodic state: every step the bar showed, up to the one it was in when the signal came
    assert STEPS_PER_EPOCH < shown <= saved["global_step"] < 2 * STEPS_PER_EPOCH
    assert saved["epoch"] == 1 and saved["optimizer_states"][0]["state"]
    stop_line = output.strip().splitlines()[-1]
    assert f"stopped by {signum.name}" in stop_line and f"at step {saved['global_step']}" in stop_line
    assert str(at_signal) in stop_line and "Traceback" not in output
    assert not list(checkpoints.glob("*.partial"))

    assert main(fit_args(root, "--trainer.max_epochs=2", f"--ckpt_path={at_signal}")) == 0
    resumed = torch.load(checkpoints / "last.ckpt", weights_only=True)
    assert resumed["global_step"] == 2 * STEPS_PER_EPOCH and resumed["epoch"] == 1
    # the second run trained exactly the steps the first one had not: none lost, none repeated
    assert logged_steps(root, 1) == list(range(saved["global_step"], 2 * STEPS_PER_EPOCH))
