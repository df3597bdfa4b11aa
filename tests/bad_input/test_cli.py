"""Bad input through every ``rdn-kornia`` subcommand: exit status 2 and one ``error:`` line that names the problem,
nothing of the user's overwritten, no code run from a data file."""

import errno
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from rdn_kornia import RDNFeature, RDNMatcher, apps
from rdn_kornia.apps import match_memory
from rdn_kornia.cli import main
from rdn_kornia.memory import available_memory

#: the matcher that ``rdn-kornia match`` builds by default, whose memory the command estimates
_COMMAND_MATCHER = RDNMatcher()  # the match command's: its grid capped at MATCHER_MAX_KEYPOINTS


@pytest.fixture
def pair(tmp_path, photo):
    paths = []
    for name, crop in (("a.png", photo[0, :, 100:196, 100:228]), ("b.png", photo[0, :, 104:200, 108:236])):
        Image.fromarray((crop.permute(1, 2, 0).numpy() * 255).astype("uint8")).save(tmp_path / name)
        paths.append(str(tmp_path / name))
    return paths


def _error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("error: "), err
    return err[-1]


def test_missing_and_damaged_images_are_named(tmp_path, pair, capsys):
    garbage = tmp_path / "garbage.jpg"
    garbage.write_bytes(os.urandom(2000))
    for bad in (tmp_path / "missing.png", garbage):
        assert main(["match", str(bad), pair[1], "--output", str(tmp_path / "m.png")]) == 2
        assert str(bad) in _error(capsys)


def test_a_folder_or_fifo_given_as_an_image_is_named_as_such(tmp_path, pair, capsys):
    """A folder named like an image, or a FIFO (which a reader would wait on for ever), is refused before opening."""
    folder, fifo = tmp_path / "dir.jpg", tmp_path / "pipe.png"
    folder.mkdir()
    os.mkfifo(fifo)
    for bad, what in ((folder, "is a folder"), (fifo, "not a regular file")):
        for images in ([str(bad), pair[1]], [pair[0], str(bad)]):
            assert main(["match", *images, "--output", str(tmp_path / "m.png")]) == 2
            line = _error(capsys)
            assert str(bad) in line and what in line and "not found" not in line, line
    assert not (tmp_path / "m.png").exists()


def test_a_stride_wider_than_the_image_names_the_stride_and_the_size(tmp_path, pair, capsys):
    assert main(["match", *pair, "--stride", "100000", "--output", str(tmp_path / "m.png")]) == 2
    line = _error(capsys)
    assert "--stride" in line and "a.png" in line and "128 x 96 px" in line and "at most 96" in line, line
    assert "too small" not in line
    assert main(["match", *pair, "--stride", "96", "--output", str(tmp_path / "m.png")]) == 0  # the bound it names


def test_the_memory_estimate_counts_the_dense_map_and_shrinks_with_max_size():
    side, matcher = 10_000, RDNMatcher(RDNFeature.from_pretrained(bf16=False))
    whole = match_memory((side, side), (side, side), None, matcher)
    assert whole >= 128 * 4 * side * side  # at least FEN's dense float32 map of image 1, the largest tensor
    assert match_memory((side, side), (side, side), 1024, matcher) < whole / 20
    assert match_memory((side, side), (side, side), None) < whole / 10  # no matcher on the CPU: the files alone
    assert match_memory((2 * side, side), (side, side), None, matcher) > whole
    # the matcher's own estimate, the one it refuses pairs by, is the part that is not the files'
    files = match_memory((side, side), (side, side), None)
    assert whole - files == matcher.peak_memory((side, side), (side, side))
    assert 2**20 <= available_memory()


def test_an_image_too_large_for_memory_is_refused_from_its_header(tmp_path, pair, capsys, monkeypatch):
    """A 20000 x 20000 PNG of zeros (a few MB on disk) at --max-size 0: refused in one line before decoding."""
    big = tmp_path / "big.png"
    Image.new("L", (20_000, 20_000)).save(big, compress_level=1)
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", None)  # a trusted file: PIL's own bomb check does not stop it
    if match_memory((20_000, 20_000), (128, 96), None, _COMMAND_MATCHER) <= available_memory():
        pytest.skip("this machine has the memory to match a 20000 x 20000 image")

    def decode(*args, **kwargs):
        raise AssertionError("the image was decoded before its size was checked")

    monkeypatch.setattr(apps, "read_image", decode)
    assert main(["match", str(big), pair[1], "--max-size", "0", "--output", str(tmp_path / "m.png")]) == 2
    line = _error(capsys)
    assert str(big) in line and "20000 x 20000 px" in line and "--max-size 0" in line and "GiB available" in line
    fitting = int(re.search(r"pass --max-size (\d+)", line).group(1))  # the advice holds
    assert match_memory((20_000, 20_000), (128, 96), fitting, _COMMAND_MATCHER) <= available_memory()
    assert match_memory((20_000, 20_000), (128, 96), 2 * fitting, _COMMAND_MATCHER) > available_memory()
    assert not (tmp_path / "m.png").exists()


@pytest.fixture
def full_disk(tmp_path, monkeypatch):
    """A folder on a 256 kB tmpfs that the test fills (mounted where this runs as root), else a folder whose PNG
    writes fail with ENOSPC half-way (``Figure.savefig`` patched); yields the folder and a function that fills it."""
    folder = tmp_path / "disk"
    folder.mkdir()
    mount = ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(folder)]
    mounted = os.geteuid() == 0 and subprocess.run(mount, capture_output=True).returncode == 0

    def fill() -> None:
        if mounted:
            with open(folder / "filler", "wb", buffering=0) as filler:
                try:
                    while True:
                        filler.write(b"\0" * 4096)
                except OSError as error:
                    assert error.errno == errno.ENOSPC
        else:
            from matplotlib.figure import Figure

            def savefig(self, path, **kwargs):
                Path(path).write_bytes(b"\x89PNG half")
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

            monkeypatch.setattr(Figure, "savefig", savefig)

    yield folder, fill
    if mounted:
        subprocess.run(["umount", str(folder)], check=True)


def test_a_full_disk_names_the_output_and_keeps_the_earlier_one(tmp_path, pair, capsys, full_disk):
    folder, fill = full_disk
    output = folder / "matches.png"
    assert main(["match", *pair, "--stride", "8", "--output", str(output)]) == 0  # the user's earlier output
    earlier = output.read_bytes()
    capsys.readouterr()
    fill()
    assert main(["match", *pair, "--overwrite", "--output", str(output)]) == 2
    line = _error(capsys)
    assert str(output) in line and "No space left on device" in line, line
    assert output.read_bytes() == earlier  # whole: the new picture never replaced it
    assert not list(folder.glob(".*.partial"))


def test_an_existing_output_is_refused_and_kept(tmp_path, pair, capsys):
    output = tmp_path / "m.png"
    output.write_bytes(b"mine")
    assert main(["match", *pair, "--output", str(output)]) == 2
    assert "exists; pass --overwrite" in _error(capsys) and output.read_bytes() == b"mine"
    onnx = tmp_path / "rdn.onnx"
    onnx.write_bytes(b"mine")
    assert main(["export-onnx", "--random-init", "1", "--output", str(onnx), "--height", "32", "--width", "32"]) == 2
    assert "exists" in _error(capsys) and onnx.read_bytes() == b"mine"


@pytest.mark.parametrize(
    ("content", "message"),
    [(b"", "empty (0 bytes)"), (os.urandom(300), "not a PyTorch checkpoint"), (b"PK\x03\x04" + bytes(40), "damaged")],
)
def test_bad_weights_files_say_why_without_unsafe_advice(tmp_path, pair, capsys, content, message):
    weights = tmp_path / "w.pt"
    weights.write_bytes(content)
    assert main(["match", *pair, "--weights", str(weights), "--output", str(tmp_path / "m.png")]) == 2
    line = _error(capsys)
    assert str(weights) in line and message in line and "weights_only" not in line


def test_matcher_options_are_checked(tmp_path, pair, capsys):
    assert main(["match", *pair, "--threshold", "0.8", "--output", str(tmp_path / "m.png")]) == 2
    assert "'mnn' has no ratio threshold" in _error(capsys)
    assert main(["match", *pair, "--matcher", "smnn", "--threshold", "1.5", "--output", str(tmp_path / "m.png")]) == 2
    assert "(0, 1]" in _error(capsys)


def test_evaluate_names_the_missing_benchmark(tmp_path, capsys):
    assert main(["evaluate", "--dataset", "realphoto", "--root", str(tmp_path / "nowhere"), "--output", "x"]) == 2
    assert "rdn-kornia corpus" in _error(capsys)
    assert main(["evaluate", "--dataset", "hpatches", "--root", str(tmp_path / "nowhere"), "--output", "x"]) == 2
    assert "nowhere" in _error(capsys)


def test_demo_names_an_unknown_photo(tmp_path, capsys):
    assert main(["demo", "--photo", "astronaut", "--output", str(tmp_path / "d.png")]) == 2
    assert "astronaut" in _error(capsys)


def test_extract_and_match_pairs_refuse_what_they_cannot_use(tmp_path, capsys):
    features = tmp_path / "features.h5"
    assert main(["extract", "--image-dir", str(tmp_path / "none"), "--output", str(features)]) == 2
    assert "none" in _error(capsys)
    (tmp_path / "pairs.txt").write_text("a.png b.png\n")
    assert main(["match-pairs", "--features", str(features), "--pairs", str(tmp_path / "pairs.txt"),
                 "--output", str(tmp_path / "m.h5")]) == 2  # fmt: skip
    assert "features.h5" in _error(capsys)


def _block(monkeypatch, package: str) -> None:
    """Make ``package`` unimportable, as where its extra is not installed; modules that imported it are reloaded."""
    for module in [name for name in sys.modules if name == package or name.startswith(package + ".")]:
        monkeypatch.delitem(sys.modules, module)
    monkeypatch.setitem(sys.modules, package, None)
    for module in ("rdn_kornia.apps", "rdn_kornia.data", "rdn_kornia.data.builtin", "rdn_kornia.evaluation"):
        monkeypatch.delitem(sys.modules, module, raising=False)


def test_a_missing_extra_names_it_and_match_needs_none(tmp_path, pair, capsys, monkeypatch):
    _block(monkeypatch, "matplotlib")
    assert main(["match", *pair, "--output", str(tmp_path / "m.png")]) == 0  # drawn with Pillow, a core dependency
    _block(monkeypatch, "skimage")
    assert main(["demo", "--random-init", "1", "--output", str(tmp_path / "d.png")]) == 2  # its photos: scikit-image
    assert "pip install 'rdn-kornia[eval]'" in _error(capsys)
    assert not (tmp_path / "d.png").exists()


def test_a_config_file_runs_no_code(tmp_path, monkeypatch):
    """A class_path may name only classes of rdn_kornia, Lightning and torch.optim / torch.utils.data: the module of
    a callback class elsewhere is never imported, so its top-level code never runs."""
    marker = tmp_path / "ran"
    (tmp_path / "planted.py").write_text(
        f"open({str(marker)!r}, 'w').close()\nimport lightning\n\nclass Planted(lightning.Callback):\n    pass\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    config = tmp_path / "evil.yaml"
    config.write_text("trainer:\n  callbacks:\n    - class_path: planted.Planted\n")
    tagged = tmp_path / "tagged.yaml"
    tagged.write_text(f"!!python/object/apply:os.system ['touch {marker}']\n")
    for path in (config, tagged):
        with pytest.raises(SystemExit) as exit:
            main(["fit", "--config", str(path), "--trainer.default_root_dir", str(tmp_path / "run")])
        assert exit.value.code != 0 and not marker.exists()
    import jsonargparse._common

    assert not jsonargparse._common.parsing_settings["import_paths_enforced"]  # restored for the host process


def test_the_console_script_reports_in_one_line(tmp_path):
    import subprocess

    result = subprocess.run(
        [sys.executable, "-m", "rdn_kornia.cli", "match", str(tmp_path / "x.png"), str(tmp_path / "y.png")],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2 and result.stderr.strip().count("\n") == 0 and "x.png" in result.stderr


def test_sixteen_bit_grey_images_match_like_eight_bit_ones(tmp_path, photo, capsys):
    grey = (photo[0].mean(0)[80:208, 80:240].numpy() * 65535).astype(np.uint16)
    Image.fromarray(grey).save(tmp_path / "a16.png")
    Image.fromarray((grey // 257).astype(np.uint8)).save(tmp_path / "a8.png")
    counts = []
    for name in ("a16.png", "a8.png"):
        path = str(tmp_path / name)
        assert main(["match", path, path, "--stride", "8", "--output", str(tmp_path / f"{name}.out.png")]) == 0
        counts.append(int(capsys.readouterr().out.split(" matches")[0].split()[-1]))
    assert counts[0] >= 0.95 * counts[1] > 0
