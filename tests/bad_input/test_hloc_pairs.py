"""Hostile pairs files and features for ``match-pairs`` and ``match-dense``: colliding hloc pair keys, names outside
the image folder, descriptors of two sizes, binary and FIFO pairs files. Each is refused with exit status 2 and one
``error:`` line naming the file and the culprit, before anything is written."""

import os
import shutil
import stat
import threading
from pathlib import Path

import h5py
import numpy as np
import pytest

from rdn_kornia.cli import main
from rdn_kornia.hloc import names_to_pair
from tests.hloc.helpers import extract, read, save

NAMES = ["c.jpg", "q-x.jpg", "q/x.jpg"]  # names_to_pair writes 'q/x.jpg' as 'q-x.jpg'
DENSE = ["--random-init", "1", "--stride", "8", "--device", "cpu", "--no-bf16", "--max-residual", "none"]


@pytest.fixture(scope="module")
def extracted(tmp_path_factory, photo) -> Path:
    root = tmp_path_factory.mktemp("pairs")
    for index, name in enumerate(NAMES):
        save(photo, root / "images" / name, 200 + 6 * index, 180 + 4 * index, 96, 64)
    save(photo, root / "outside.jpg", 150, 150, 96, 64)  # beside the image folder, not in it
    extract(root / "images", root / "features.h5")
    return root


@pytest.fixture
def inputs(extracted, tmp_path) -> dict[str, Path]:
    """The image folder and a copy of its features file, a pairs file to fill and an empty output folder."""
    (tmp_path / "out").mkdir()
    return {
        "images": extracted / "images",
        "features": Path(shutil.copyfile(extracted / "features.h5", tmp_path / "features.h5")),
        "pairs": tmp_path / "pairs.txt",
        "out": tmp_path / "out",
    }


def command(name: str, inputs: dict[str, Path]) -> list[str]:
    out, pairs = inputs["out"], str(inputs["pairs"])
    if name == "match-pairs":
        return [name, "--features", str(inputs["features"]), "--pairs", pairs, "--output", str(out / "matches.h5")]
    return [name, "--image-dir", str(inputs["images"]), "--pairs", pairs, "--features", str(out / "feats.h5"),
            "--matches", str(out / "matches.h5")] + DENSE  # fmt: skip


def refused(argv: list[str], capsys) -> str:
    """Run the command line, which must refuse in one ``error:`` line; that line."""
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


@pytest.mark.parametrize("program", ["match-pairs", "match-dense"])
@pytest.mark.parametrize("second", ["q-x.jpg c.jpg", "c.jpg q-x.jpg"], ids=["same-order", "reversed"])
def test_colliding_pair_keys_are_refused_naming_both_pairs_on_every_run(inputs, capsys, program, second):
    inputs["pairs"].write_text(f"q/x.jpg c.jpg\n{second}\n")
    for _ in range(2):  # a re-run refuses the same way: no half-written output makes it "done"
        line = refused(command(program, inputs), capsys)
        assert str(inputs["pairs"]) in line and "'q/x.jpg c.jpg'" in line and f"'{second}'" in line
        assert list(inputs["out"].iterdir()) == []


def test_a_collision_never_touches_an_existing_output(inputs, capsys):
    inputs["pairs"].write_text("q/x.jpg c.jpg\n")
    assert main(command("match-pairs", inputs)) == 0
    matches = inputs["out"] / "matches.h5"
    content = matches.read_bytes()
    inputs["pairs"].write_text("q/x.jpg c.jpg\nq-x.jpg c.jpg\n")  # the stored group must not serve the second
    assert "'q-x.jpg c.jpg'" in refused(command("match-pairs", inputs), capsys)
    assert matches.read_bytes() == content and sorted(p.name for p in inputs["out"].iterdir()) == ["matches.h5"]


def test_names_that_flatten_alike_but_keys_that_differ_are_matched(inputs):
    inputs["pairs"].write_text("q/x.jpg c.jpg\nq-x.jpg q/x.jpg\n")
    assert main(command("match-pairs", inputs)) == 0
    keys = sorted(read(inputs["out"] / "matches.h5"))
    assert keys == sorted([names_to_pair("q/x.jpg", "c.jpg"), names_to_pair("q-x.jpg", "q/x.jpg")])


@pytest.mark.parametrize("program", ["match-pairs", "match-dense"])
@pytest.mark.parametrize("name", ["../outside.jpg", "q/../../outside.jpg", "ABSOLUTE", "./c.jpg", "q//x.jpg"])
def test_names_outside_the_image_folder_are_refused_by_both(inputs, capsys, program, name):
    name = str(inputs["images"].parent / "outside.jpg") if name == "ABSOLUTE" else name
    inputs["pairs"].write_text(f"c.jpg q/x.jpg\n{name} c.jpg\n")
    line = refused(command(program, inputs), capsys)
    assert f"{inputs['pairs']}:2: image name {name!r} leaves the image folder" in line
    assert list(inputs["out"].iterdir()) == []


def test_descriptors_of_two_sizes_are_refused_before_any_pair_is_written(inputs, capsys):
    with h5py.File(inputs["features"], "a") as file:
        count = file["c.jpg/descriptors"].shape[1]
        del file["c.jpg/descriptors"]
        file["c.jpg"].create_dataset("descriptors", data=np.random.rand(128, count).astype(np.float32))
    inputs["pairs"].write_text("q/x.jpg q-x.jpg\nq/x.jpg c.jpg\n")  # the first pair could be matched
    line = refused(command("match-pairs", inputs), capsys)
    assert str(inputs["features"]) in line and "'q/x.jpg c.jpg'" in line
    assert "'q/x.jpg' has 256-D descriptors, 'c.jpg' 128-D" in line
    assert list(inputs["out"].iterdir()) == []


@pytest.mark.parametrize("program", ["match-pairs", "match-dense"])
@pytest.mark.parametrize(
    ("content", "message"),
    [(b"\xff\xfe" + os.urandom(300), "is not UTF-8 text"), (b"c.jpg q/x.jpg\nc.jpg\x00q-x.jpg\n", ":2: a NUL byte")],
    ids=["not-utf8", "nul"],
)
def test_a_binary_pairs_file_is_named(inputs, capsys, program, content, message):
    inputs["pairs"].write_bytes(content)
    line = refused(command(program, inputs), capsys)
    assert str(inputs["pairs"]) in line and message in line
    assert list(inputs["out"].iterdir()) == []


@pytest.mark.parametrize("program", ["match-pairs", "match-dense"])
def test_a_fifo_pairs_file_is_not_a_regular_file_and_is_never_opened(inputs, capsys, program):
    os.mkfifo(inputs["pairs"])
    # a writer at the other end: a run that opened the FIFO would read an empty file, not hang the test
    thread = threading.Thread(target=lambda: open(inputs["pairs"], "w").close(), daemon=True)
    thread.start()
    try:
        line = refused(command(program, inputs), capsys)
    finally:
        os.close(os.open(inputs["pairs"], os.O_RDONLY | os.O_NONBLOCK))  # lets the writer's open return
        thread.join(timeout=10)
    assert f"pairs file {inputs['pairs']} is not a regular file" in line and "not found" not in line
    assert stat.S_ISFIFO(os.stat(inputs["pairs"]).st_mode) and list(inputs["out"].iterdir()) == []
