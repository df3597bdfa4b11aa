"""Two runs on one output, as two real ``rdn-kornia`` processes: the second refuses in one line naming the output and
the first's PID, the first completes, and a lock left by a killed run blocks nobody.

A first run is held at a known point while the second runs: ``extract`` stopped with SIGSTOP once its shard exists,
``match-pairs`` / ``match-dense`` blocked writing their first progress line to a full pipe (a stalled pager), which
they print holding the lock.
"""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from rdn_kornia.hloc.h5 import shard_path
from rdn_kornia.hloc.lock import lock_path
from tests.hloc.helpers import extract, image_folder, read, save

CLI = [sys.executable, "-m", "rdn_kornia.cli"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
FEATURE = ["--random-init", "1", "--stride", "8", "--device", "cpu"]
NAMES = [f"{index:02d}.png" for index in range(20)]
TIMEOUT = 300


@pytest.fixture
def images(tmp_path, photo) -> Path:
    root = tmp_path / "images"
    for index, name in enumerate(NAMES):
        save(photo, root / name, 10 + 17 * index, 20 + 9 * index, 128, 96)
    return root


def extract_command(images: Path, output: Path) -> list[str]:
    return CLI + ["extract", "--image-dir", str(images), "--output", str(output), "--num-workers", "0"] + FEATURE


def wait_for(condition, process: subprocess.Popen, what: str) -> None:
    deadline = time.monotonic() + TIMEOUT
    while not condition():
        assert process.poll() is None, f"the first run ended (exit {process.returncode}) before {what}"
        assert time.monotonic() < deadline, f"no {what} after {TIMEOUT} s"
        time.sleep(0.001)


def refusal(stderr: str) -> str:
    """The one ``error:`` line that a refused run ends with (no traceback before it)."""
    lines = stderr.strip().splitlines()
    assert lines and lines[-1].startswith("error: ") and "Traceback" not in stderr, stderr[-3000:]
    return lines[-1]


def finish(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.kill()  # also a stopped one
        process.wait()


@pytest.mark.slow
def test_a_second_extract_refuses_while_the_first_runs_and_the_first_completes(images, tmp_path):
    output = tmp_path / "out" / "x.h5"
    log = (tmp_path / "first.log").open("w")
    first = subprocess.Popen(extract_command(images, output), stdout=log, stderr=log, env=ENV)
    try:
        wait_for(shard_path(output, 0).exists, first, "live shard")
        os.kill(first.pid, signal.SIGSTOP)  # mid-run, holding the lock and its open shard
        assert first.poll() is None and shard_path(output, 0).exists()
        second = subprocess.run(extract_command(images, output), capture_output=True, text=True, env=ENV,
                                timeout=TIMEOUT)  # fmt: skip
        assert second.returncode == 2
        line = refusal(second.stderr)
        assert str(output) in line and f"PID {first.pid} " in line
        assert shard_path(output, 0).exists()  # the live shard is not taken for an interrupted run's
        os.kill(first.pid, signal.SIGCONT)
        assert first.wait(timeout=TIMEOUT) == 0, (tmp_path / "first.log").read_text()[-3000:]
    finally:
        finish(first)
        log.close()
    assert sorted(read(output)) == NAMES
    assert sorted(path.name for path in output.parent.iterdir()) == ["x.h5"]  # no shard or lock left


@pytest.mark.slow
def test_two_extracts_started_two_seconds_apart_leave_every_image(images, tmp_path):
    output = tmp_path / "out" / "x.h5"
    first = subprocess.Popen(extract_command(images, output), stderr=subprocess.PIPE, text=True, env=ENV)
    second = None
    try:
        time.sleep(2)
        second = subprocess.Popen(extract_command(images, output), stderr=subprocess.PIPE, text=True, env=ENV)
        errors = {second: second.communicate(timeout=TIMEOUT)[1], first: first.communicate(timeout=TIMEOUT)[1]}
    finally:
        for process in (first, second):
            if process is not None:
                finish(process)
    assert sorted(process.returncode for process in errors) in ([0, 0], [0, 2]), errors  # refused, or all done
    for process, other in ((first, second), (second, first)):
        if process.returncode == 2:
            line = refusal(errors[process])
            assert str(output) in line and f"PID {other.pid} " in line
    assert sorted(read(output)) == NAMES
    assert sorted(path.name for path in output.parent.iterdir()) == ["x.h5"]


@pytest.mark.slow
def test_a_lock_left_by_a_killed_extract_blocks_nobody(images, tmp_path):
    output = tmp_path / "out" / "x.h5"
    first = subprocess.Popen(extract_command(images, output), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             env=ENV)  # fmt: skip
    try:
        wait_for(shard_path(output, 0).exists, first, "live shard")
        first.kill()
        first.wait()
    finally:
        finish(first)
    assert lock_path(output).read_text().startswith(f"{first.pid} on ")  # the killed run's, left behind
    second = subprocess.run(extract_command(images, output), capture_output=True, text=True, env=ENV,
                            timeout=TIMEOUT)  # fmt: skip
    assert second.returncode == 0, second.stderr[-3000:]
    assert sorted(read(output)) == NAMES
    assert sorted(path.name for path in output.parent.iterdir()) == ["x.h5"]


@pytest.fixture
def pair_inputs(tmp_path, photo) -> dict[str, Path]:
    images = image_folder(tmp_path / "images", photo)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.png sub/b.ppm\n")
    return {"images": images, "pairs": pairs, "features": extract(images, tmp_path / "features.h5")}


def matcher_command(command: str, inputs: dict[str, Path], outputs: dict[str, Path]) -> list[str]:
    if command == "match-pairs":
        return CLI + [command, "--features", str(inputs["features"]), "--pairs", str(inputs["pairs"]),
                      "--output", str(outputs["matches"]), "--device", "cpu"]  # fmt: skip
    return CLI + [command, "--image-dir", str(inputs["images"]), "--pairs", str(inputs["pairs"]),
                  "--features", str(outputs["features"]), "--matches", str(outputs["matches"]), "--no-bf16",
                  "--max-residual", "none"] + FEATURE  # fmt: skip


def full_pipe() -> tuple[int, int]:
    """A pipe whose buffer is full: the first write to its write end blocks until the read end is drained."""
    read_end, write_end = os.pipe()
    os.set_blocking(write_end, False)
    try:
        while True:
            os.write(write_end, b"x" * 4096)
    except BlockingIOError:
        pass
    os.set_blocking(write_end, True)
    return read_end, write_end


def drain(read_end: int) -> None:
    while os.read(read_end, 1 << 16):
        pass


@pytest.mark.slow
@pytest.mark.parametrize(
    ("command", "shared"),
    [("match-pairs", "matches"), ("match-dense", "matches"), ("match-dense", "features")],
    ids=["match-pairs", "match-dense", "match-dense-features-only"],
)
def test_a_second_matcher_run_refuses_while_the_first_holds_its_output(pair_inputs, tmp_path, command, shared):
    out = tmp_path / "out"
    outputs = {"features": out / "feats.h5", "matches": out / "matches.h5"}
    others = {**outputs, "matches" if shared == "features" else "features": out / "other.h5"}
    first_locks = ["matches.h5.lock"] if command == "match-pairs" else ["feats.h5.lock", "matches.h5.lock"]
    read_end, write_end = full_pipe()
    log = (tmp_path / "first.log").open("w")
    first = subprocess.Popen(matcher_command(command, pair_inputs, outputs), stdout=write_end, stderr=log, env=ENV)
    os.close(write_end)
    try:
        held = lock_path(outputs[shared])
        wait_for(lambda: held.exists() and held.read_text().startswith(f"{first.pid} on "), first, "lock")
        second = subprocess.run(matcher_command(command, pair_inputs, others), capture_output=True, text=True,
                                env=ENV, timeout=TIMEOUT)  # fmt: skip
        assert second.returncode == 2
        line = refusal(second.stderr)
        assert str(outputs[shared]) in line and f"PID {first.pid} " in line
        assert sorted(path.name for path in out.iterdir()) == first_locks  # the second run wrote nothing
        drainer = threading.Thread(target=drain, args=(read_end,))
        drainer.start()
        assert first.wait(timeout=TIMEOUT) == 0, (tmp_path / "first.log").read_text()[-3000:]
        drainer.join(timeout=TIMEOUT)
    finally:
        finish(first)
        log.close()
        os.close(read_end)
    assert "a.png/sub-b.ppm" in read(outputs["matches"])
    written = ["matches.h5"] if command == "match-pairs" else ["feats.h5", "matches.h5"]
    assert sorted(path.name for path in out.iterdir()) == written  # and the first let go of its locks
