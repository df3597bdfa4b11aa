"""match-dense: RDNMatcher's sub-pixel matches as hloc's features.h5 + matches.h5 (keypoints merged per image),
the merge rule, refusals, the command line and runs killed at chosen writes."""

from functools import partial
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from kornia.geometry.transform import translate

from rdn_kornia import RDNFeature, RDNMatcher
from rdn_kornia.cli import main
from rdn_kornia.feature import MAX_KEYPOINTS
from rdn_kornia.hloc import match_dense, merge_keypoints, names_to_pair
from rdn_kornia.hloc.dense import DENSE_MAX_KEYPOINTS
from rdn_kornia.hloc.h5 import SETTINGS_ATTR, complete_names
from rdn_kornia.image import read_image
from tests.bad_input.test_writers_killed import run

from .helpers import contents, read, save

SHIFT = (2.5, 1.25)  # the content of shifted.png is that of view.png moved right and down by this, in pixels
PAIRS = "a.png b.png\nsub/c.ppm a.png\n"  # of the killed runs
QUIET = {"max_size": None, "progress": False}


@pytest.fixture(scope="module")
def matcher() -> RDNMatcher:
    return RDNMatcher(RDNFeature.from_pretrained())


@pytest.fixture(scope="module")
def images(tmp_path_factory, photo) -> Path:
    """96 x 128 crops: a.png, b.png and sub/c.ppm (a moved by integer shifts), view.png and shifted.png."""
    root = tmp_path_factory.mktemp("dense") / "images"
    save(photo, root / "a.png", 200, 180, 128, 96)
    save(photo, root / "b.png", 205, 183, 128, 96)  # b(x, y) = a(x + 5, y + 3)
    save(photo, root / "sub" / "c.ppm", 196, 176, 128, 96)  # c(x, y) = a(x - 4, y - 4)
    save(photo, root / "view.png", 200, 180, 128, 96)
    save(translate(photo, torch.tensor([SHIFT])), root / "shifted.png", 200, 180, 128, 96)
    return root


def write_pairs(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def dense(images: Path, folder: Path, pairs: str, matcher: RDNMatcher, **kwargs) -> tuple[Path, Path]:
    folder.mkdir(exist_ok=True)
    pairs_path = write_pairs(folder.parent / f"{folder.name}-pairs.txt", pairs)
    kwargs = {**QUIET, **kwargs}
    return match_dense(images, pairs_path, folder / "features.h5", folder / "matches.h5", matcher, **kwargs)


def hloc_matches(matches: Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """hloc's ``get_matches``: keypoint index pairs (K, 2) of ``name0``, ``name1`` (the pair stored in either order)
    and their scores (K,)."""
    with h5py.File(matches, "r") as file:
        reverse = names_to_pair(name0, name1) not in file
        group = file[names_to_pair(name1, name0) if reverse else names_to_pair(name0, name1)]
        matches0, scores0 = group["matches0"][()], group["matching_scores0"][()]
    index = np.flatnonzero(matches0 != -1)
    pairs = np.stack([index, matches0[index]], -1)
    return (pairs[:, ::-1] if reverse else pairs), scores0[index]


def rdn_matches(matcher: RDNMatcher, images: Path, name0: str, name1: str, max_size: int | None = None):
    """RDNMatcher's keypoints (M, 2) of both images in original-image pixels (hloc's rule) and confidences (M,)."""
    image0, image1 = read_image(images / name0, max_size), read_image(images / name1, max_size)
    out = matcher({"image0": image0, "image1": image1})
    mapped = []
    for image, keypoints in ((image0, out["keypoints0"]), (image1, out["keypoints1"])):
        scale = np.array([128 / image.shape[-1], 96 / image.shape[-2]])
        mapped.append((keypoints.numpy().astype(np.float64) + 0.5) * scale - 0.5)
    return mapped[0], mapped[1], out["confidence"].numpy()


def sequential_merge(points: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """The merge rule point by point: the keypoints, and each point's distance to its nearest keypoint."""
    keypoints: list[np.ndarray] = []
    for point in points:
        if not keypoints or np.linalg.norm(np.array(keypoints, np.float64) - point, axis=1).min() >= tolerance:
            keypoints.append(point)
    kept = np.array(keypoints, np.float32).reshape(-1, 2)
    return kept, np.linalg.norm(points[:, None].astype(np.float64) - kept[None], axis=2).min(1, initial=np.inf)


def test_merge_keypoints_follows_the_rule_point_by_point():
    chain = np.array([[0, 0], [0.25, 0], [0.75, 0], [0.4375, 0], [0, 0]], np.float32)
    keypoints, index = merge_keypoints(chain, 0.5)  # 0.75 is 0.5 or more from 0: kept; 0.4375 is nearer 0.75
    assert keypoints.tolist() == [[0, 0], [0.75, 0]] and index.tolist() == [0, 0, 1, 1, 0]
    rng = np.random.default_rng(0)
    for _ in range(50):  # clusters of points, some repeated exactly, at several tolerances
        centres = rng.uniform(-5, 30, (20, 2))
        points = centres[rng.integers(0, 20, 150)] + rng.normal(0, rng.choice([0.1, 0.4, 1.0]), (150, 2))
        points = np.concatenate([points, points[:40]]).astype(np.float32)
        tolerance = float(rng.choice([0.25, 0.5, 1.0, 3.0]))
        keypoints, index = merge_keypoints(points, tolerance)
        expected, nearest = sequential_merge(points, tolerance)
        np.testing.assert_array_equal(keypoints, expected)
        distance = np.linalg.norm(points.astype(np.float64) - keypoints[index], axis=1)
        np.testing.assert_allclose(distance, nearest)
        assert (distance < tolerance).all()
    empty, index = merge_keypoints(np.zeros((0, 2), np.float32), 0.5)
    assert empty.shape == (0, 2) and index.shape == (0,)


def test_files_have_hlocs_layout(images, tmp_path, matcher):
    pairs = "a.png sub/c.ppm\n# retrieval\nsub/c.ppm a.png\nb.png sub/c.ppm\n"  # the reverse pair is matched once
    features, matches = dense(images, tmp_path / "out", pairs, matcher)
    assert sorted(p.name for p in features.parent.iterdir()) == ["features.h5", "matches.h5"]  # no pairs cache left
    feats = read(features)
    assert sorted(feats) == ["a.png", "b.png", "sub/c.ppm"]
    with h5py.File(features, "r") as file, h5py.File(matches, "r") as file_m:
        assert isinstance(file["sub"]["c.ppm"], h5py.Group)
        assert file.attrs[SETTINGS_ATTR] == file_m.attrs[SETTINGS_ATTR]
        assert all(file[name]["keypoints"].attrs["uncertainty"] == 1.0 for name in feats)
        assert sorted(file_m) == ["a.png", "b.png"] and list(file_m["a.png"]) == ["sub-c.ppm"]
        assert sorted(file_m["a.png"]["sub-c.ppm"]) == ["matches0", "matching_scores0"]
        pairs = [("a.png", "sub/c.ppm"), ("b.png", "sub/c.ppm")]
        groups = {pair: {key: value[()] for key, value in file_m[names_to_pair(*pair)].items()} for pair in pairs}
    for group in feats.values():
        assert sorted(group) == ["image_size", "keypoints", "scores"]  # no descriptors
        keypoints, scores = group["keypoints"], group["scores"]
        assert keypoints.dtype == np.float32 and keypoints.ndim == 2 and keypoints.shape[1] == 2
        assert scores.dtype == np.float32 and scores.shape == (len(keypoints),) and np.isfinite(scores).all()
        assert group["image_size"].tolist() == [128, 96]
    for (name0, name1), group in groups.items():
        matches0, scores0 = group["matches0"], group["matching_scores0"]
        size0, size1 = len(feats[name0]["keypoints"]), len(feats[name1]["keypoints"])
        assert matches0.dtype == np.int32 and matches0.shape == (size0,)
        assert scores0.dtype == np.float32 and scores0.shape == (size0,)
        matched = matches0 > -1
        assert matched.sum() > 100 and (matches0[~matched] == -1).all() and matches0.max() < size1
        assert len(set(matches0[matched].tolist())) == matched.sum()  # one-to-one
        assert (scores0[~matched] == 0).all() and (scores0[matched] != 0).all()
        assert (feats[name0]["scores"][matched] >= scores0[matched]).all()  # a keypoint's best confidence


@pytest.mark.parametrize("pairs", ["a.png b.png\na.png sub/c.ppm\n", "a.png b.png\nsub/c.ppm a.png\n"])
def test_a_keypoint_matched_in_two_pairs_is_one_keypoint(images, tmp_path, matcher, pairs):
    grid = RDNMatcher(matcher.feature, refine=False)  # grid points in both images: the known answer is exact
    features, matches = dense(images, tmp_path / "out", pairs, grid)
    names = [line.split() for line in pairs.splitlines()]
    points_of_a, indices_of_a = [], []
    for name0, name1 in names:
        keypoints0, keypoints1, _ = rdn_matches(grid, images, name0, name1)
        side = 0 if name0 == "a.png" else 1
        points_of_a.append({tuple(point) for point in (keypoints0, keypoints1)[side].tolist()})
        found, _ = hloc_matches(matches, name0, name1)
        assert len(found) == len(keypoints0)  # distinct grid points: no match is lost to a merge
        indices_of_a.append(set(found[:, side].tolist()))
    shared = points_of_a[0] & points_of_a[1]
    assert len(shared) > 100
    keypoints_a = read(features)["a.png"]["keypoints"]
    assert len(keypoints_a) == len(points_of_a[0] | points_of_a[1])  # each shared point counted once
    assert {tuple(point) for point in keypoints_a.tolist()} == points_of_a[0] | points_of_a[1]
    assert len(indices_of_a[0] & indices_of_a[1]) == len(shared)  # both pairs' matches index the same keypoint


@pytest.mark.parametrize("max_size", [None, 64])
def test_matches_reproduce_rdnmatchers_sub_pixel_pairs(images, tmp_path, matcher, max_size):
    tolerance = 0.5
    features, matches = dense(images, tmp_path / "out", "view.png shifted.png\n", matcher, max_size=max_size)
    keypoints0, keypoints1, confidence = rdn_matches(matcher, images, "view.png", "shifted.png", max_size)
    pixel = 1.0 if max_size is None else 128 / max_size  # one pixel of the image RDNMatcher saw, in original pixels
    assert np.abs(np.median(keypoints1 - keypoints0, axis=0) - SHIFT).max() < pixel  # follows the shift (its
    # accuracy is tests/test_matcher.py's subject; here the files must reproduce whatever RDNMatcher gives)
    feats = read(features)
    np.testing.assert_allclose(feats["view.png"]["keypoints"], keypoints0, rtol=0, atol=1e-4)  # grid: all distinct
    found, scores = hloc_matches(matches, "view.png", "shifted.png")
    assert len(found) >= 0.98 * len(keypoints0)  # few matches share a keypoint after the merge
    np.testing.assert_array_equal(scores, confidence[found[:, 0]])
    error = np.linalg.norm(feats["shifted.png"]["keypoints"][found[:, 1]] - keypoints1[found[:, 0]], axis=1)
    assert error.max() < tolerance and (error < 1e-4).mean() >= 0.95  # at RDNMatcher's points, unless merged
    assert (feats["shifted.png"]["keypoints"] % 1 != 0).any(1).mean() > 0.3  # sub-pixel positions are kept
    with h5py.File(features, "r") as file:
        assert file["shifted.png"]["keypoints"].attrs["uncertainty"] == (1.0 if max_size is None else 2.0)


def test_bad_input_is_refused_and_outputs_left_unchanged(images, tmp_path, matcher, capsys):
    folder = tmp_path / "out"
    with pytest.raises(FileNotFoundError, match=r"no file for 1 image\(s\) named in .*pairs.txt: 'sub/missing.jpg'"):
        dense(images, folder, "a.png b.png\na.png sub/missing.jpg\n", matcher)
    assert list(folder.iterdir()) == []
    for text, error, message in (
        ("a.png\n", ValueError, r"pairs.txt:1: expected 'name0 name1'"),
        ("# nothing\n", ValueError, "holds no pairs"),
    ):
        with pytest.raises(error, match=message):
            dense(images, folder, text, matcher)
    with pytest.raises(ValueError, match="merge_tolerance must be a positive"):
        dense(images, folder, "a.png b.png\n", matcher, merge_tolerance=0)
    with pytest.raises(ValueError, match="one file"):
        match_dense(images, write_pairs(tmp_path / "p.txt", "a.png b.png\n"), folder / "x.h5", folder / "x.h5")
    assert list(folder.iterdir()) == []

    foreign = folder / "matches.h5"  # another program's matches: refused before any matching, unchanged
    with h5py.File(foreign, "w") as file:
        file.create_group("a.png").create_group("b.png").create_dataset("matches0", data=np.zeros(3, np.int32))
    content = foreign.read_bytes()
    with pytest.raises(FileExistsError, match="matches.h5 was not written by rdn-kornia"):
        dense(images, folder, "a.png b.png\n", matcher)
    assert foreign.read_bytes() == content and sorted(p.name for p in folder.iterdir()) == ["matches.h5"]

    features, matches = dense(images, folder, "a.png b.png\n", matcher, overwrite=True)
    written = features.read_bytes(), matches.read_bytes()
    capsys.readouterr()
    dense(images, folder, "a.png b.png\nb.png a.png\n", matcher)  # the same pair, once
    assert "nothing to match" in capsys.readouterr().out
    for kwargs, pairs in (({"merge_tolerance": 1.0}, "a.png b.png\n"), ({}, "a.png b.png\na.png sub/c.ppm\n")):
        with pytest.raises(FileExistsError, match="other settings"):
            dense(images, folder, pairs, matcher, **kwargs)
    assert (features.read_bytes(), matches.read_bytes()) == written
    assert sorted(p.name for p in folder.iterdir()) == ["features.h5", "matches.h5"]


def test_command_line_writes_both_and_names_bad_input(images, tmp_path, capsys):
    pairs = write_pairs(tmp_path / "pairs.txt", "a.png b.png\n")
    features, matches = tmp_path / "feats.h5", tmp_path / "matches.h5"
    command = ["match-dense", "--image-dir", str(images), "--pairs", str(pairs), "--features", str(features)]
    command += ["--matches", str(matches), "--random-init", "1", "--stride", "8", "--device", "cpu"]
    command += ["--no-bf16"]  # random weights' descriptors are nearly equal: bfloat16 scores would tie them
    command += ["--max-residual", "none"]  # and their matches too noisy for the neighbours' check
    assert main(command + ["--merge-tolerance", "0.25"]) == 0
    found, _ = hloc_matches(matches, "a.png", "b.png")
    assert len(found) > 20 and len(read(features)["a.png"]["keypoints"]) <= 16 * 12
    with h5py.File(matches, "r") as file:
        settings = file.attrs[SETTINGS_ATTR]
        assert '"merge_tolerance": 0.25' in settings and '"max_residual": null' in settings
        assert '"unchecked_below": null' in settings  # matches for tracks: the check on every pair, as sfm's
        assert f'"max_keypoints": {DENSE_MAX_KEYPOINTS}' in settings and DENSE_MAX_KEYPOINTS == MAX_KEYPOINTS
        assert '"cross_scale": null' in settings  # every pair at full size, as sfm's
    pairs.write_text("a.png nowhere.png\n")
    capsys.readouterr()
    assert main(command) == 2
    error = capsys.readouterr().err
    assert "'nowhere.png'" in error and error.count("\n") == 1


@pytest.fixture(scope="module")
def clean(images, tmp_path_factory, matcher) -> Path:
    """The outputs of an uninterrupted run of two pairs, from a forked child as the killed runs are."""
    root = tmp_path_factory.mktemp("clean")
    write_pairs(root / "pairs.txt", PAIRS)
    run(lambda: match_dense(images, root / "pairs.txt", root / "features.h5", root / "matches.h5", matcher, **QUIET))
    return root


@pytest.mark.parametrize(
    "kill_at",
    [("File.flush", 3), ("os.replace", 1), ("os.replace", 2), ("os.replace", 3), ("Path.unlink", 3)],
    ids=["mid-pairs", "before-pairs-merged", "before-features", "before-matches", "before-cache-deleted"],
)
def test_killed_run_resumes_to_the_clean_result(images, tmp_path, matcher, clean, kill_at):
    pairs = write_pairs(tmp_path / "pairs.txt", PAIRS)
    folder = tmp_path / "out"
    folder.mkdir()
    target = partial(match_dense, images, pairs, folder / "features.h5", folder / "matches.h5", matcher, **QUIET)
    assert run(target, kill_at) is None
    left = sorted(p.name for p in folder.iterdir() if not p.name.endswith((".partial", ".lock")))  # a kill leaves both
    if kill_at == ("File.flush", 3):  # the first pair was finished, the second cut short
        with h5py.File(folder / "matches.h5.pairs.h5.rank0.h5", "r") as shard:
            assert complete_names(shard) == ["a.png/b.png"]
    if kill_at == ("os.replace", 3):
        assert left == ["features.h5", "matches.h5.pairs.h5"]  # never a matches file without its features
    if kill_at == ("Path.unlink", 3):
        assert left == ["features.h5", "matches.h5", "matches.h5.pairs.h5"]
    run(target)
    for name in ("features.h5", "matches.h5"):
        assert contents(folder / name) == contents(clean / name)
    assert sorted(p.name for p in folder.iterdir()) == ["features.h5", "matches.h5"]


@pytest.mark.parametrize("kill_at", [("os.replace", 2), ("os.replace", 3)], ids=["before-features", "before-matches"])
def test_killed_overwrite_never_leaves_matches_of_other_keypoints(images, tmp_path, matcher, clean, kill_at):
    pairs = write_pairs(tmp_path / "pairs.txt", PAIRS)
    features, matches = tmp_path / "features.h5", tmp_path / "matches.h5"
    run(lambda: match_dense(images, pairs, features, matches, matcher, merge_tolerance=3.0, **QUIET))
    old = contents(features)
    target = partial(match_dense, images, pairs, features, matches, matcher, overwrite=True, **QUIET)
    assert run(target, kill_at) is None
    assert not matches.exists()  # deleted before the features it indexed were replaced
    assert (contents(features) == old) == (kill_at == ("os.replace", 2))
    run(target)
    assert contents(features) == contents(clean / "features.h5") and contents(matches) == contents(clean / "matches.h5")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["features.h5", "matches.h5", "pairs.txt"]
