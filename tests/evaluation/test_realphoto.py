"""The real-photo benchmark writer on tiny synthetic corpora: layout, geometry of the views, determinism, refusals."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from kornia.geometry import transform_points, warp_perspective
from PIL import Image

from rdn_kornia.evaluation import HPatchesSequences
from rdn_kornia.evaluation.realphoto import write_realphoto_benchmark
from rdn_kornia.image import read_image

LONG_SIDE = 640
pytestmark = pytest.mark.slow  # writes 640 px sequences: seconds per benchmark


def smooth_photo(width: int, height: int, seed: int) -> np.ndarray:
    coarse = np.random.default_rng(seed).integers(0, 256, (12, 16, 3), dtype=np.uint8)
    return np.asarray(Image.fromarray(coarse).resize((width, height), Image.Resampling.BICUBIC))


def point_photo(width: int, height: int) -> np.ndarray:
    """Black with one bright Gaussian spot at the centre: a point whose image any view must show at H(point)."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    spot = np.exp(-((x - (width - 1) / 2) ** 2 + (y - (height - 1) / 2) ** 2) / (2 * 3.0**2))
    return np.repeat((255 * spot).round().astype(np.uint8)[..., None], 3, -1)


def write_corpus(folder: Path, photos: dict[str, tuple[np.ndarray, str]]) -> Path:
    (folder / "images").mkdir(parents=True)
    entries = []
    for image_id, (array, split) in photos.items():
        path = folder / "images" / f"{image_id}.png"
        Image.fromarray(array).save(path)
        entries.append({"id": image_id, "path": f"images/{image_id}.png", "kind": "photo", "split": split,
                        "image_sha256": hashlib.sha256(path.read_bytes()).hexdigest()})  # fmt: skip
    (folder / "manifest.json").write_text(json.dumps({"max_side": 1600, "images": entries, "duplicates": []}))
    return folder


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_corpus(
        tmp_path_factory.mktemp("corpus"),
        {"alpha": (smooth_photo(960, 720, 0), "test"), "beta": (smooth_photo(720, 960, 1), "test"),
         "gamma": (smooth_photo(960, 720, 2), "train")},
    )  # fmt: skip


@pytest.fixture(scope="module")
def bench(corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_realphoto_benchmark(corpus, tmp_path_factory.mktemp("bench") / "realphoto", sequences_per_photo=1)


def test_layout_reads_as_hpatches_with_test_photos_only(bench: Path) -> None:
    dataset = HPatchesSequences(bench, exclude=())
    assert dataset.sequences == ["i_alpha_0", "i_beta_0", "v_alpha_0", "v_beta_0"]
    assert len(dataset) == 20
    for pair in dataset:
        assert max(pair.image0.shape[-2:]) == LONG_SIDE
        assert pair.image1.shape == pair.image0.shape
        if pair.kind == "i":
            assert torch.equal(pair.H_0to1, torch.eye(3, dtype=torch.float64))
            assert not torch.equal(pair.image0, pair.image1)  # every view is changed
    conf = json.loads((bench / "benchmark.json").read_text())
    assert [photo["id"] for photo in conf["photos"]] == ["alpha", "beta"]
    assert conf["version"] == 1 and conf["seed"] == 0 and len(conf["files"]) == 4 * 11


def test_viewpoint_homographies_map_reference_pixels_to_the_views(bench: Path) -> None:
    for sequence in ("v_alpha_0", "v_beta_0"):
        reference = read_image(bench / sequence / "1.ppm")
        height, width = reference.shape[-2:]
        for view in range(2, 7):
            image = read_image(bench / sequence / f"{view}.ppm")
            H = torch.from_numpy(np.loadtxt(bench / sequence / f"H_1_{view}"))
            # the view warped back into the reference must equal the reference where both have content
            back = warp_perspective(image, torch.linalg.inv(H).float()[None], (height, width), align_corners=True)
            valid = warp_perspective(torch.ones_like(image), torch.linalg.inv(H).float()[None], (height, width),
                                     align_corners=True) > 0.999  # fmt: skip
            assert valid.float().mean() > 0.1
            error = (back - reference).abs()[valid].mean()
            assert error < 0.03, (sequence, view, float(error))
            assert (image - reference).abs().mean() > 2 * error  # the view really moved


def test_the_last_views_are_strong(bench: Path) -> None:
    for sequence in ("v_alpha_0", "v_beta_0"):
        height, width = read_image(bench / sequence / "1.ppm").shape[-2:]
        centre = torch.tensor([[[(width - 1) / 2, (height - 1) / 2]]], dtype=torch.float64)
        H = torch.from_numpy(np.loadtxt(bench / sequence / "H_1_6"))
        affine = torch.autograd.functional.jacobian(lambda p: transform_points(H[None], p), centre)[0, 0, :, 0, 0]
        scale, angle = affine.det().abs().sqrt(), torch.atan2(affine[1, 0] - affine[0, 1], affine[0, 0] + affine[1, 1])
        assert 0.45 < scale < 2.2 and abs(torch.rad2deg(angle)) < 50
        assert not torch.allclose(H, torch.eye(3, dtype=torch.float64), atol=0.05)


def test_a_point_lands_where_the_homography_says(tmp_path: Path) -> None:
    corpus = write_corpus(tmp_path / "corpus", {"spot": (point_photo(960, 720), "test")})
    root = write_realphoto_benchmark(corpus, tmp_path / "bench", sequences_per_photo=1, seed=3)
    reference = read_image(root / "v_spot_0" / "1.ppm")[0, 0]
    peak0 = torch.tensor(np.unravel_index(int(reference.argmax()), reference.shape)[::-1], dtype=torch.float64)
    assert torch.allclose(peak0, torch.tensor([319.0, 239.0], dtype=torch.float64), atol=1.0)
    for view in range(2, 7):
        image = read_image(root / "v_spot_0" / f"{view}.ppm")[0, 0]
        H = torch.from_numpy(np.loadtxt(root / "v_spot_0" / f"H_1_{view}"))
        expected = transform_points(H[None], torch.tensor([[[319.5, 239.5]]], dtype=torch.float64))[0, 0]
        inside = (expected >= 3).all() and expected[0] < image.shape[1] - 3 and expected[1] < image.shape[0] - 3
        if inside:
            weights = image.double() * (image > 0.5 * image.max())
            ys, xs = torch.meshgrid(torch.arange(image.shape[0]), torch.arange(image.shape[1]), indexing="ij")
            found = torch.stack([(weights * xs).sum(), (weights * ys).sum()]) / weights.sum()
            assert torch.allclose(found, expected, atol=1.5), (view, found, expected)


def test_same_seed_same_files_other_seed_other_views(corpus: Path, bench: Path, tmp_path: Path) -> None:
    again = write_realphoto_benchmark(corpus, tmp_path / "again", sequences_per_photo=1)
    assert (again / "benchmark.json").read_text() == (bench / "benchmark.json").read_text()
    other = write_realphoto_benchmark(corpus, tmp_path / "other", sequences_per_photo=1, seed=1)
    files, other_files = (json.loads((root / "benchmark.json").read_text())["files"] for root in (bench, other))
    assert files["v_alpha_0/1.ppm"] == other_files["v_alpha_0/1.ppm"]  # the same reference
    assert files["v_alpha_0/6.ppm"] != other_files["v_alpha_0/6.ppm"]


def test_refuses_another_benchmark_and_foreign_folders(corpus: Path, bench: Path, tmp_path: Path) -> None:
    stamp = (bench / "benchmark.json").stat().st_mtime_ns
    assert write_realphoto_benchmark(corpus, bench, sequences_per_photo=1) == bench
    assert (bench / "benchmark.json").stat().st_mtime_ns == stamp
    with pytest.raises(FileExistsError, match="another configuration"):
        write_realphoto_benchmark(corpus, bench, sequences_per_photo=1, seed=5)
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("x")
    with pytest.raises(FileExistsError, match="holds no benchmark.json"):
        write_realphoto_benchmark(corpus, tmp_path / "foreign")
    with pytest.raises(ValueError, match="long_side must be at least 640"):
        write_realphoto_benchmark(corpus, tmp_path / "small", long_side=320)
    with pytest.raises(ValueError, match="version=2"):
        write_realphoto_benchmark(corpus, tmp_path / "v2", version=2)
    with pytest.raises(FileNotFoundError, match="no corpus manifest"):
        write_realphoto_benchmark(tmp_path / "nowhere", tmp_path / "x")
