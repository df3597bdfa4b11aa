"""Bad files into every file reader: a missing, empty, random, truncated or foreign file is refused by name.

Each reader gets a valid file written in its real layout, then that file is damaged. Missing files raise
:class:`FileNotFoundError`, all others :class:`ValueError`, and every message names the file. Where a hostile file
has a right answer (16- and 32-bit images, a truncated image's header), the test asserts the answer.
"""

from __future__ import annotations

import io
import os
import pickle
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from PIL import Image

from rdn_kornia.data.megadepth import MegaDepthPairDataset, read_depth
from rdn_kornia.data.scene_info import read_scene_info
from rdn_kornia.evaluation.datasets import HPatchesSequences, MegaDepth1500
from rdn_kornia.image import image_size, read_image

from ..evaluation.layouts import MEGADEPTH_SCENE, translation, write_hpatches, write_megadepth


@dataclass
class Reader:
    """A reader of one file: ``write(tmp_path)`` writes a valid layout and returns the file to damage and a call."""

    write: Callable[[Path], tuple[Path, Callable[[], object]]]
    foreign: Callable[[Path], None]  # writes a well-formed file of the wrong content at the path


def _image(tmp_path: Path, reader: Callable[[Path], object]) -> tuple[Path, Callable[[], object]]:
    path = tmp_path / "photo.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)).save(path)
    return path, lambda: reader(path)


def _scene_info(tmp_path: Path) -> tuple[Path, Callable[[], object]]:
    root = write_megadepth(tmp_path)
    path = root / "megadepth_test_1500_scene_info" / f"{MEGADEPTH_SCENE}.npz"
    return path, lambda: read_scene_info(path, ["image_paths", "pair_infos"])


def _depth(tmp_path: Path) -> tuple[Path, Callable[[], object]]:
    path = tmp_path / "0000.h5"
    with h5py.File(path, "w") as file:
        file.create_dataset("depth", data=np.random.default_rng(0).random((60, 80), dtype=np.float32))
    return path, lambda: read_depth(path)


def _hpatches(tmp_path: Path) -> tuple[Path, Callable[[], object]]:
    root = write_hpatches(tmp_path / "hpatches", {"v_fixture": [translation(k, 0) for k in range(2, 7)]})
    return root / "v_fixture" / "4.ppm", lambda: list(HPatchesSequences(root))


def _hpatches_homography(tmp_path: Path) -> tuple[Path, Callable[[], object]]:
    root = write_hpatches(tmp_path / "hpatches", {"v_fixture": [translation(k, 0) for k in range(2, 7)]})
    return root / "v_fixture" / "H_1_4", lambda: list(HPatchesSequences(root))


def _megadepth1500(tmp_path: Path) -> tuple[Path, Callable[[], object]]:
    root = write_megadepth(tmp_path)
    return root / "megadepth_test_1500_scene_info" / f"{MEGADEPTH_SCENE}.npz", lambda: list(MegaDepth1500(root))


def _megadepth1500_image(tmp_path: Path) -> tuple[Path, Callable[[], object]]:
    root = write_megadepth(tmp_path)
    return root / "Undistorted_SfM" / "0015" / "images" / "1.jpg", lambda: list(MegaDepth1500(root))


def _text(path: Path) -> None:
    path.write_text("P6 this is not an image\n")


def _h5_without_depth(path: Path) -> None:
    with h5py.File(path, "w") as file:
        file.create_dataset("disparity", data=np.ones((4, 4), np.float32))


def _npz_without_keys(path: Path) -> None:
    np.savez(path, image_paths=np.array(["a.jpg"]))


READERS = {
    "read_image": Reader(lambda tmp_path: _image(tmp_path, read_image), _text),
    "image_size": Reader(lambda tmp_path: _image(tmp_path, image_size), _text),
    "read_scene_info": Reader(_scene_info, lambda path: path.write_bytes(pickle.dumps(["a", "list"]))),
    "read_depth": Reader(_depth, _h5_without_depth),
    "HPatchesSequences image": Reader(_hpatches, _text),
    "HPatchesSequences homography": Reader(_hpatches_homography, lambda path: path.write_text("1 0 0\n0 1 0\n")),
    "MegaDepth1500 scene info": Reader(_megadepth1500, _npz_without_keys),
    "MegaDepth1500 image": Reader(_megadepth1500_image, _text),
}


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


DAMAGES: dict[str, Callable[[Path, Reader], None]] = {
    "missing": lambda path, reader: path.unlink(),
    "empty": lambda path, reader: path.write_bytes(b""),
    "random bytes": lambda path, reader: path.write_bytes(np.random.default_rng(1).bytes(4096)),
    "truncated": lambda path, reader: _truncate(path),
    "wrong content": lambda path, reader: reader.foreign(path),
}


@pytest.mark.parametrize("damage", DAMAGES)
@pytest.mark.parametrize("reader", READERS)
def test_a_damaged_file_is_refused_by_name(tmp_path: Path, reader: str, damage: str) -> None:
    path, read = READERS[reader].write(tmp_path)
    read()  # the valid layout reads
    DAMAGES[damage](path, READERS[reader])
    if (reader, damage) == ("image_size", "truncated"):
        assert read() == (160, 120)  # the header is intact, and the header is all it reads
        return
    error = FileNotFoundError if damage == "missing" else ValueError
    with pytest.raises(error) as raised:
        read()
    assert path.name in str(raised.value), str(raised.value)
    assert "\n" not in str(raised.value)


def test_a_16_bit_grey_photo_keeps_its_range(tmp_path: Path) -> None:
    """Issue 11: convert("RGB") clipped 16-bit grey to 255 of 65535, saturating nearly the whole photo."""
    y, x = np.mgrid[0:64, 0:96]
    values = (0.5 + 0.25 * np.sin(x / 7.0) + 0.2 * np.cos(y / 5.0)) * 65535
    grey = values.round().astype(np.uint16)
    for name, image in {"grey.png": Image.fromarray(grey), "grey.tif": Image.fromarray(grey)}.items():
        image.save(tmp_path / name)
    Image.fromarray(grey.astype(">u2")).save(tmp_path / "big_endian.tif")
    for name in ("grey.png", "grey.tif", "big_endian.tif"):
        with Image.open(tmp_path / name) as opened:
            assert opened.mode.startswith("I;16"), (name, opened.mode)
        image = read_image(tmp_path / name)
        assert image.shape == (1, 3, 64, 96)
        reference = torch.from_numpy(grey / 65535.0).float().expand(1, 3, 64, 96)
        assert (image - reference).abs().max() < 1e-4, name
        assert (image == 1.0).float().mean() < 0.01, name


def test_32_bit_integer_and_signed_16_bit_tiffs_use_their_types_range(tmp_path: Path) -> None:
    int32 = np.array([[0, 2**30, 2**31 - 1]], np.int32)
    Image.fromarray(int32).save(tmp_path / "int32.tif")
    torch.testing.assert_close(read_image(tmp_path / "int32.tif")[0, :, 0], torch.tensor([0.0, 0.5, 1.0]).expand(3, 3))
    Image.fromarray(np.array([[0, 16384, 32767]], np.uint16)).save(tmp_path / "int16.tif", tiffinfo={339: 2})
    with Image.open(tmp_path / "int16.tif") as opened:
        assert opened.mode == "I"  # PIL widens signed 16-bit TIFFs to 32-bit
    torch.testing.assert_close(read_image(tmp_path / "int16.tif")[0, 0, 0], torch.tensor([0.0, 16384 / 32767, 1.0]))
    Image.fromarray(np.array([[-5, 10]], np.int32)).save(tmp_path / "negative.tif")
    with pytest.raises(ValueError, match=r"negative.tif.*\[-5, 10\]"):
        read_image(tmp_path / "negative.tif")


@pytest.mark.parametrize(
    ("values", "accepted"), [([0.0, 0.25, 1.0], True), ([0.0, 128.0, 255.0], False), ([0.0, np.nan, 1.0], False)]
)
def test_float_images_must_be_in_unit_range(tmp_path: Path, values: list[float], accepted: bool) -> None:
    Image.fromarray(np.array([values], np.float32)).save(tmp_path / "float.tif")
    if accepted:
        torch.testing.assert_close(read_image(tmp_path / "float.tif")[0, 1, 0], torch.tensor(values))
        return
    with pytest.raises(ValueError, match=r"float.tif.*outside \[0, 1\]"):
        read_image(tmp_path / "float.tif")


def test_a_decompression_bomb_is_a_value_error_naming_file_size_and_limit(tmp_path: Path, monkeypatch) -> None:
    Image.fromarray(np.zeros((100, 120), np.uint8)).save(tmp_path / "bomb.png")
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)  # PIL refuses above twice its limit: 2000 < 12000 pixels
    for read in (read_image, image_size, lambda path: read_image(path, max_size=10)):
        with pytest.raises(ValueError, match=r"bomb.png.*12000 pixels.*MAX_IMAGE_PIXELS.*max_size"):
            read(tmp_path / "bomb.png")


def _object_array(*items: object) -> np.ndarray:
    array = np.empty(len(items), dtype=object)
    array[:] = list(items)
    return array


def test_a_d2net_scene_info_reads_without_pickle_rights(tmp_path: Path) -> None:
    """D2-Net's layout: object arrays of paths with None, of per-image matrices, and of dicts of 2-D points."""
    points = {7: np.array([10.5, 20.5]), 9: np.array([1.5, 2.5])}
    np.savez(
        tmp_path / "0000.npz",
        image_paths=_object_array("Undistorted_SfM/0000/images/a.jpg", None),
        depth_paths=_object_array("phoenix/S6/zl548/MegaDepth_v1/0000/dense0/depths/a.h5", None),
        intrinsics=_object_array(np.eye(3), None),
        overlap_matrix=np.array([[-1.0, 0.5], [0.5, -1.0]]),
        points3D_id_to_2D=_object_array(points, {}),
        points3D_id_to_ndepth=_object_array({7: np.float64(0.9)}, {}),
    )
    info = read_scene_info(tmp_path / "0000.npz")
    assert info["image_paths"].tolist() == ["Undistorted_SfM/0000/images/a.jpg", None]
    assert np.array_equal(info["intrinsics"][0], np.eye(3)) and info["intrinsics"][1] is None
    assert info["points3D_id_to_2D"][0].keys() == points.keys()
    assert np.array_equal(info["points3D_id_to_2D"][0][9], points[9])
    assert info["points3D_id_to_ndepth"][0][7] == 0.9 and info["overlap_matrix"].dtype == np.float64
    assert list(read_scene_info(tmp_path / "0000.npz", ["overlap_matrix"])) == ["overlap_matrix"]


def test_a_scene_info_written_by_numpy_1_reads(tmp_path: Path) -> None:
    """D2-Net's files come from numpy 1, whose np.save pickles with protocol 3 and names numpy.core."""
    array = _object_array("a.jpg", None, np.eye(3))
    stream = io.BytesIO()
    np.lib.format.write_array_header_1_0(stream, np.lib.format.header_data_from_array_1_0(array))
    pickled = pickle.dumps(array, protocol=3).replace(b"numpy._core.", b"numpy.core.")  # protocol 3: names as text
    assert b"numpy.core.multiarray" in pickled
    data = stream.getvalue() + pickled
    with zipfile.ZipFile(tmp_path / "0000.npz", "w") as archive:
        archive.writestr("image_paths.npy", data)
    paths = read_scene_info(tmp_path / "0000.npz")["image_paths"]
    assert paths[:2].tolist() == ["a.jpg", None] and np.array_equal(paths[2], np.eye(3))


class _Payload:
    """Pickles as a call of ``function(argument)``: what a crafted scene info does."""

    def __init__(self, function: Callable, argument: str) -> None:
        self.function, self.argument = function, argument

    def __reduce__(self):
        return self.function, (self.argument,)


@pytest.mark.parametrize("container", ["npz", "npy", "pickle"])
@pytest.mark.parametrize(("function", "refused"), [(os.system, "system"), (eval, "builtins.eval")])
def test_a_crafted_scene_info_runs_no_code(tmp_path: Path, container: str, function: Callable, refused: str) -> None:
    marker = tmp_path / "marker"
    command = f"touch {marker}" if function is os.system else f"open({str(marker)!r}, 'w').close()"
    payload = _object_array("Undistorted_SfM/0000/images/a.jpg", _Payload(function, command))
    path = tmp_path / "scene_info" / "0000.npz"
    path.parent.mkdir()
    if container == "npz":
        np.savez(path, image_paths=payload, intrinsics=_object_array(np.eye(3), None))
    elif container == "npy":
        with path.open("wb") as file:
            np.save(file, np.array({"image_paths": payload}, dtype=object), allow_pickle=True)
    else:
        path.write_bytes(pickle.dumps({"image_paths": payload}))
    readers = [
        lambda: read_scene_info(path),
        lambda: MegaDepthPairDataset(tmp_path, ["0000"], scene_info_dir=path.parent),  # training
        lambda: MegaDepth1500(tmp_path, scene_info=path.parent),  # evaluation
    ]
    for read in readers:
        with pytest.raises(ValueError, match=rf"0000.npz.*refused the global .*{refused}"):
            read()
    assert not marker.exists()
