"""The real-3D pose benchmark builder: its source list, files read by blob id, reference cameras, the pair rule, the
pose agreement, and the whole build on a rendered scene with known cameras (``tests/sfm/scene.py``)."""

from __future__ import annotations

import io
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

pycolmap = pytest.importorskip("pycolmap")

from rdn_kornia import RDNMatcher  # noqa: E402
from rdn_kornia.cli import main  # noqa: E402
from rdn_kornia.evaluation.datasets import MegaDepth1500  # noqa: E402
from rdn_kornia.evaluation.metrics import relative_pose_error  # noqa: E402
from rdn_kornia.evaluation.posebench import (  # noqa: E402
    SIFT,
    PairCovisibility,
    PairSelection,
    align_similarity,
    build_posebench,
    covisibility,
    git_blob_id,
    load_posebench_sources,
    pose_agreement,
    prepare_scene_images,
    read_reference_poses,
    read_source_file,
    select_pairs,
)
from rdn_kornia.feature import build_rdn_feature  # noqa: E402

from ..sfm.scene import camera_centres, look_at, write_scene  # noqa: E402

REPOSITORY = "owner/photos"
_GIT = ["git", "-c", "user.name=test", "-c", "user.email=test@example.com", "-c", "commit.gpgsign=false"]


def _commit(folder: Path, files: dict[str, bytes]) -> None:
    """A git repository in ``folder`` with ``files`` (path: content) committed."""
    for path, data in files.items():
        (folder / path).parent.mkdir(parents=True, exist_ok=True)
        (folder / path).write_bytes(data)
    for command in (["init", "-q"], ["add", "-A"], ["commit", "-q", "-m", "photos"]):
        subprocess.run([*_GIT, *command], cwd=folder, check=True, capture_output=True)


def _bare_clone(source: Path, repos: Path, repository: str = REPOSITORY) -> Path:
    """``repos/<owner>+<name>/repo``, a git directory without a work tree, as the command's help suggests."""
    target = repos / repository.replace("/", "+") / "repo"
    subprocess.run(["git", "clone", "-q", "--bare", str(source), str(target)], check=True, capture_output=True)
    return target


def _source_list(scenes: dict[str, dict], split: dict[str, list[str]]) -> dict:
    repository = {"url": f"https://github.com/{REPOSITORY}", "commit": "0" * 40, "licence": "test", "credit": "test"}
    return {"repositories": {REPOSITORY: repository}, "scenes": scenes, "split": split}


def _scene(files: dict[str, str], folder: str = "images", **extra) -> dict:
    return {"repository": REPOSITORY, "folder": folder, "files": files, **extra}


def _rotation(seed: int) -> np.ndarray:
    """A random rotation (3, 3), det +1, not symmetric."""
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _look_at_pose(centre: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = look_at(centre)
    pose[:3, 3] = -pose[:3, :3] @ centre
    return pose


def _strecha(K: np.ndarray, rotation: np.ndarray, centre: np.ndarray, size: tuple[int, int]) -> bytes:
    """A Strecha ``.camera`` file: K rows, distortion, R rows (camera to world), C, width height."""
    rows = [*K, np.zeros(3), *rotation, centre, np.asarray(size, np.float64)]
    return "".join(" ".join(f"{value:.17g}" for value in row) + "\n" for row in rows).encode()


# ---------------------------------------------------------------------------------------------------------------
# the source list
# ---------------------------------------------------------------------------------------------------------------


def test_shipped_source_list_places_each_scene_once_with_blob_ids_of_every_file():
    sources = load_posebench_sources()
    placed = [scene for split in ("validation", "test") for scene in sources["split"][split]]
    assert sorted(placed) == sorted(sources["scenes"]) and len(set(placed)) == len(placed)
    for name, scene in sources["scenes"].items():
        blobs = list(scene["files"].values()) + list(scene.get("reference", {}).get("files", {}).values())
        assert all(len(blob) == 40 and int(blob, 16) >= 0 for blob in blobs), name
        if "reference" in scene:  # one camera file per image: read_reference_poses reads them by image name
            assert set(scene["reference"]["files"]) == {f"{image}.camera" for image in scene["files"]}, name


_THREE = {"a.png": "1" * 40, "b.png": "2" * 40, "c.png": "3" * 40}


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda s: s.pop("split"), r"lacks \['split'\]"),
        (lambda s: s["scenes"]["one"].update(repository="other/repo"), "scene one names unknown repository"),
        (lambda s: s["scenes"]["one"]["files"].pop("c.png"), "scene one lists 2 images; a pose scene needs at least 3"),
        (lambda s: s["split"]["test"].remove("two"), r"unplaced \['two'\]"),
        (lambda s: s["split"]["test"].append("one"), r"twice \['one'\]"),
        (lambda s: s["split"]["test"].append("three"), r"unknown \['three'\]"),
    ],
)
def test_source_list_errors_name_the_file_and_the_scene(tmp_path: Path, damage, message: str):
    sources = _source_list(
        {"one": _scene(dict(_THREE)), "two": _scene(dict(_THREE))}, {"validation": ["one"], "test": ["two"]}
    )
    path = tmp_path / "sources.json"
    path.write_text(json.dumps(sources))
    assert load_posebench_sources(path)["split"] == {"validation": ["one"], "test": ["two"]}  # valid before
    damage(sources)
    path.write_text(json.dumps(sources))
    with pytest.raises(ValueError, match=message) as error:
        load_posebench_sources(path)
    assert str(path) in str(error.value)


def test_source_list_missing_or_not_json(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="posebench source list not found"):
        load_posebench_sources(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json is not JSON"):
        load_posebench_sources(tmp_path / "bad.json")


# ---------------------------------------------------------------------------------------------------------------
# files by blob id
# ---------------------------------------------------------------------------------------------------------------


def test_git_blob_id_is_git_s_own(tmp_path: Path):
    for data in (b"", b"hello\n", bytes(range(256)) * 3):
        git = subprocess.run(["git", "hash-object", "--stdin"], input=data, capture_output=True, check=True)
        assert git_blob_id(data) == git.stdout.decode().strip()


@pytest.fixture
def photos(tmp_path: Path) -> tuple[Path, dict[str, bytes]]:
    """A committed repository of two small files."""
    files = {"images/a.txt": b"first\n", "images/b.txt": b"second\n"}
    source = tmp_path / "source"
    source.mkdir()
    _commit(source, files)
    return source, files


def test_read_source_file_from_a_checkout_and_from_git_directories(tmp_path: Path, photos):
    source, files = photos
    blob = git_blob_id(files["images/b.txt"])
    repos = tmp_path / "repos"
    checkout = repos / REPOSITORY.replace("/", "+")
    checkout.parent.mkdir()
    source.rename(checkout)
    assert read_source_file(repos, REPOSITORY, "images/b.txt", blob) == b"second\n"  # the file at its path
    (checkout / "images" / "b.txt").unlink()  # only .git/ holds it now: read by blob id
    assert read_source_file(repos, REPOSITORY, "images/b.txt", blob) == b"second\n"
    bare = tmp_path / "bare"
    bare.mkdir()
    _bare_clone(checkout, bare)  # <owner>+<name>/repo
    assert read_source_file(bare, REPOSITORY, "images/b.txt", blob) == b"second\n"


def test_read_source_file_refuses_another_content_and_a_missing_blob(tmp_path: Path, photos):
    source, files = photos
    repos = tmp_path / "repos"
    _bare_clone(source, repos)
    (source / "images" / "a.txt").write_bytes(b"changed\n")  # a checkout whose file is not the listed blob
    checkout = tmp_path / "checkout"
    (checkout / REPOSITORY.replace("/", "+")).mkdir(parents=True)
    (source / "images").rename(checkout / REPOSITORY.replace("/", "+") / "images")
    listed, changed = git_blob_id(files["images/a.txt"]), git_blob_id(b"changed\n")
    with pytest.raises(ValueError, match=f"{REPOSITORY}:images/a.txt has blob id {changed}, not the listed {listed}"):
        read_source_file(checkout, REPOSITORY, "images/a.txt", listed)
    absent = git_blob_id(b"never committed\n")
    with pytest.raises(FileNotFoundError, match=f"lacks images/c.txt \\(blob {absent}\\)"):
        read_source_file(repos, REPOSITORY, "images/c.txt", absent)


def test_read_source_file_names_the_missing_folder_and_how_to_fetch_it(tmp_path: Path):
    with pytest.raises(FileNotFoundError) as error:
        read_source_file(tmp_path / "repos", REPOSITORY, "a.txt", "0" * 40)
    assert str(tmp_path / "repos" / "owner+photos") in str(error.value)
    assert f"git clone https://github.com/{REPOSITORY}" in str(error.value)
    (tmp_path / "repos" / "owner+photos").mkdir(parents=True)  # neither the file nor a git directory
    with pytest.raises(FileNotFoundError, match="holds neither a.txt nor a git directory"):
        read_source_file(tmp_path / "repos", REPOSITORY, "a.txt", "0" * 40)


# ---------------------------------------------------------------------------------------------------------------
# scene images and reference cameras
# ---------------------------------------------------------------------------------------------------------------


def _encoded(image: Image.Image, format: str, **options) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format=format, **options)
    return buffer.getvalue()


@pytest.fixture
def image_scene(tmp_path: Path) -> tuple[dict, Path, dict[str, bytes]]:
    """A scene of three files in a checkout: a JPEG stored sideways (40 x 20, EXIF orientation 6: turn it 90 degrees
    clockwise to view; red on its top half), a 30 x 10 PNG and a 16 x 8 PNG."""
    stored = np.zeros((20, 40, 3), np.uint8)
    stored[:10] = (255, 0, 0)
    stored[10:] = (0, 0, 255)
    exif = Image.Exif()
    exif[0x0112] = 6  # orientation
    exif[0x010F] = "rdn-test"  # camera make: kept for COLMAP's prior
    files = {
        "rotated.jpg": _encoded(Image.fromarray(stored), "JPEG", exif=exif, quality=95),
        "wide.png": _encoded(Image.fromarray(np.full((10, 30, 3), 128, np.uint8)), "PNG"),
        "small.png": _encoded(Image.fromarray(np.full((8, 16, 3), 64, np.uint8)), "PNG"),
    }
    repos = tmp_path / "repos"
    for name, data in files.items():
        (repos / "owner+photos" / "images").mkdir(parents=True, exist_ok=True)
        (repos / "owner+photos" / "images" / name).write_bytes(data)
    sources = _source_list({"s": _scene({name: git_blob_id(data) for name, data in files.items()})}, {"test": ["s"]})
    return sources, repos, files


def test_scene_images_are_upright_and_shrunk_to_the_long_side(tmp_path: Path, image_scene):
    sources, repos, files = image_scene
    folder = tmp_path / "prepared"
    assert prepare_scene_images(sources, "s", repos, folder, long_side=20) == ["rotated.jpg", "small.png", "wide.png"]
    with Image.open(folder / "rotated.jpg") as rotated:
        assert rotated.size == (10, 20)  # upright 20 x 40, shrunk by 2
        assert rotated.getexif().get(0x0112) is None and rotated.getexif().get(0x010F) == "rdn-test"
        pixels = np.asarray(rotated.convert("RGB"), np.float64)
    assert (pixels[:, -2:, 0] > 200).all() and (pixels[:, -2:, 2] < 60).all()  # the stored top: now on the right
    assert (pixels[:, :2, 2] > 200).all() and (pixels[:, :2, 0] < 60).all()
    with Image.open(folder / "wide.png") as wide:
        assert wide.size == (20, 7) and wide.format == "PNG"
    assert (folder / "small.png").read_bytes() == files["small.png"]  # never enlarged: the file as listed


def test_scene_images_keep_their_size_without_a_long_side(tmp_path: Path, image_scene):
    sources, repos, files = image_scene
    prepare_scene_images(sources, "s", repos, tmp_path / "prepared", long_side=None)
    assert (tmp_path / "prepared" / "wide.png").read_bytes() == files["wide.png"]
    with Image.open(tmp_path / "prepared" / "rotated.jpg") as rotated:
        assert rotated.size == (20, 40) and rotated.getexif().get(0x0112) is None  # only turned upright
    with pytest.raises(ValueError, match="unknown posebench scene 'none'"):
        prepare_scene_images(sources, "none", repos, tmp_path / "other", long_side=None)


def test_strecha_cameras_give_the_projection_k_rt_x_minus_c(tmp_path: Path):
    K = np.array([[500.0, 0.0, 160.0], [0.0, 510.0, 120.0], [0.0, 0.0, 1.0]])
    cameras = {f"{index}.jpg": (_rotation(index), np.array([1.0, -2.0, 0.5]) * index) for index in range(3)}
    texts = {
        f"{name}.camera": _strecha(K, rotation, centre, (320, 240)) for name, (rotation, centre) in cameras.items()
    }
    folder = tmp_path / "repos" / "owner+photos" / "cameras"
    folder.mkdir(parents=True)
    for name, text in texts.items():
        (folder / name).write_bytes(text)
    reference = {"format": "strecha", "folder": "cameras", "files": {n: git_blob_id(t) for n, t in texts.items()}}
    scene = _scene({name: "0" * 40 for name in cameras}, reference=reference)
    sources = _source_list({"s": scene, "plain": _scene(dict(_THREE))}, {"test": ["s", "plain"]})
    poses = read_reference_poses(sources, "s", tmp_path / "repos")
    points = np.random.default_rng(0).normal(size=(5, 3)) * 4.0
    for name, (rotation, centre) in cameras.items():
        pose = poses[name]
        assert pose.shape == (4, 4) and pose.dtype == np.float64 and pose[3].tolist() == [0, 0, 0, 1]
        projected = (K @ (pose[:3, :3] @ points.T + pose[:3, 3:])).T
        expected = (K @ rotation.T @ (points - centre).T).T
        np.testing.assert_allclose(projected[:, :2] / projected[:, 2:], expected[:, :2] / expected[:, 2:], atol=1e-9)
    assert read_reference_poses(sources, "plain", tmp_path / "repos") is None
    (folder / "0.jpg.camera").write_bytes(texts["0.jpg.camera"].rsplit(b"\n", 2)[0] + b"\n")  # without the size
    reference["files"]["0.jpg.camera"] = git_blob_id((folder / "0.jpg.camera").read_bytes())
    with pytest.raises(ValueError, match=r"cameras/0.jpg.camera is not a Strecha camera \(26 numbers\)"):
        read_reference_poses(sources, "s", tmp_path / "repos")
    reference["format"] = "bundler"
    with pytest.raises(ValueError, match="unknown reference camera format 'bundler'"):
        read_reference_poses(sources, "s", tmp_path / "repos")


# ---------------------------------------------------------------------------------------------------------------
# alignment and pose agreement
# ---------------------------------------------------------------------------------------------------------------


def test_align_similarity_recovers_a_known_similarity_and_never_a_reflection():
    source = np.random.default_rng(1).normal(size=(8, 3))
    rotation, shift = _rotation(2), np.array([3.0, -1.0, 0.25])
    scale, found_rotation, found_shift = align_similarity(source, 2.5 * source @ rotation.T + shift)
    assert scale == pytest.approx(2.5, rel=1e-12)
    np.testing.assert_allclose(found_rotation, rotation, atol=1e-12)
    np.testing.assert_allclose(found_shift, shift, atol=1e-12)
    mirrored = source * np.array([1.0, 1.0, -1.0])  # no rotation maps it: the best one is still a rotation
    _, found_rotation, _ = align_similarity(source, mirrored)
    assert np.linalg.det(found_rotation) == pytest.approx(1.0)


def _truth(count: int = 4) -> dict[str, np.ndarray]:
    return {f"view{index}": _look_at_pose(centre) for index, centre in enumerate(camera_centres(count))}


def _in_another_frame(poses: dict[str, np.ndarray], scale: float, rotation: np.ndarray, shift: np.ndarray) -> dict:
    """The same cameras in the world ``scale * rotation @ X + shift`` (world-to-camera poses)."""
    moved = {}
    for name, pose in poses.items():
        centre = -pose[:3, :3].T @ pose[:3, 3]
        other = np.eye(4)
        other[:3, :3] = pose[:3, :3] @ rotation.T
        other[:3, 3] = -other[:3, :3] @ (scale * rotation @ centre + shift)
        moved[name] = other
    return moved


PAIRS = [(f"view{i}", f"view{j}") for i in range(4) for j in range(i + 1, 4)]


def test_pose_agreement_of_the_same_cameras_in_another_frame_and_scale():
    truth = _truth()
    report = pose_agreement(truth, _in_another_frame(truth, 3.5, _rotation(3), np.array([5.0, 1.0, -2.0])), PAIRS)
    assert (report["pairs"], report["missing"], report["common_images"]) == (6, 0, 4)
    assert report["rotation_deg"]["max"] < 1e-4 and report["translation_deg"]["max"] < 1e-4
    assert report["auc"] == pytest.approx({"@5": 1.0, "@10": 1.0, "@20": 1.0}, abs=1e-6)
    assert report["aligned"]["rotation_deg"]["max"] < 1e-4 and report["aligned"]["centre_error"]["max"] < 1e-9


def test_pose_agreement_of_one_turned_camera_and_of_missing_ones():
    truth, angle = _truth(), 3.0
    other = _in_another_frame(truth, 0.5, _rotation(4), np.array([0.0, 2.0, 1.0]))
    turn = _rotation(5)  # about a random axis by `angle`: R_delta = exp(angle * axis^)
    axis = np.array([turn[2, 1] - turn[1, 2], turn[0, 2] - turn[2, 0], turn[1, 0] - turn[0, 1]])
    axis /= np.linalg.norm(axis)
    hat = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    delta = np.eye(3) + np.sin(np.radians(angle)) * hat + (1 - np.cos(np.radians(angle))) * hat @ hat
    centre = -other["view3"][:3, :3].T @ other["view3"][:3, 3]
    other["view3"][:3, :3] = delta @ other["view3"][:3, :3]  # turned where it stands
    other["view3"][:3, 3] = -other["view3"][:3, :3] @ centre
    report = pose_agreement(truth, other, PAIRS)
    assert report["rotation_deg"]["max"] == pytest.approx(angle, abs=1e-6)  # the 3 pairs with view3
    assert report["rotation_deg"]["median"] == pytest.approx(angle / 2, abs=1e-6)  # 0, 0, 0, 3, 3, 3
    assert report["translation_deg"]["max"] <= angle + 1e-6
    # pose AUC of errors 0, 0, 0, a, a, a (LoFTR's trapezoid): 1 - 5 a / (12 T)
    assert report["auc"] == pytest.approx({f"@{t}": 1 - 5 * angle / (12 * t) for t in (5, 10, 20)}, abs=1e-6)
    assert report["aligned"]["rotation_deg"]["max"] == pytest.approx(angle, abs=1e-6)
    assert report["aligned"]["rotation_deg"]["median"] == pytest.approx(0.0, abs=1e-6)
    assert report["aligned"]["centre_error"]["max"] < 1e-9  # the centres did not move
    del other["view0"]
    report = pose_agreement(truth, other, PAIRS)
    assert (report["pairs"], report["missing"], report["common_images"]) == (3, 3, 3)
    assert report["auc"]["@20"] < 0.5  # the 3 missing pairs count as failed
    del other["view1"]
    assert pose_agreement(truth, other, PAIRS)["aligned"] is None  # 2 common images: no alignment


# ---------------------------------------------------------------------------------------------------------------
# pairs from a reconstruction
# ---------------------------------------------------------------------------------------------------------------


def _model() -> pycolmap.Reconstruction:
    """Registered images a, b, c (ids 3, 1, 2: not in name order) at centres (0,0,0), (1,0,0), (0,1,0) looking
    along +z, and d without a pose. a and b share 3 points at depths 5, 10, 20 midway between them; a and c one
    point; a has 2 points of its own, b 1, c 2; d sees one of the points of a and b."""
    model = pycolmap.Reconstruction()
    model.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(1, "PINHOLE", 100.0, 64, 48))
    centres = {"a.png": (3, [0.0, 0.0, 0.0]), "b.png": (1, [1.0, 0.0, 0.0]), "c.png": (2, [0.0, 1.0, 0.0])}
    for name, (image_id, centre) in centres.items():
        image = pycolmap.Image(name=name, points2D=[pycolmap.Point2D(np.zeros(2)) for _ in range(8)], camera_id=1,
                               image_id=image_id)  # fmt: skip
        model.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(), -np.array(centre)))
    unposed = pycolmap.Image(name="d.png", points2D=[pycolmap.Point2D(np.zeros(2))], camera_id=1, image_id=4)
    model.add_image_with_trivial_frame(unposed)
    used = {image_id: 0 for image_id in (1, 2, 3, 4)}

    def point(xyz: list[float], *image_ids: int) -> None:
        track = pycolmap.Track()
        for image_id in image_ids:
            track.add_element(image_id, used[image_id])
            used[image_id] += 1
        model.add_point3D(np.array(xyz), track)

    point([0.5, 0.0, 5.0], 3, 1)
    point([0.5, 0.0, 10.0], 3, 1, 4)  # d's observation: d has no pose, so it counts nowhere
    point([0.5, 0.0, 20.0], 3, 1)
    point([0.0, 0.5, 10.0], 3, 2)
    point([-1.0, 0.0, 10.0], 3)
    point([-2.0, 0.0, 10.0], 3)
    point([2.0, 0.0, 10.0], 1)
    point([0.0, 2.0, 10.0], 2)
    point([0.0, 3.0, 10.0], 2)
    return model


def test_covisibility_counts_shared_points_overlap_and_median_angle():
    pairs = covisibility(_model())
    assert [(pair.i, pair.j) for pair in pairs] == [(0, 1), (0, 2), (1, 2)]  # a, b, c by name; d has no pose
    ab, ac, bc = pairs
    assert (ab.shared, ac.shared, bc.shared) == (3, 1, 0)
    assert ab.overlap == pytest.approx(3 / 4)  # a sees 6 points, b 4: the smaller set
    assert ac.overlap == pytest.approx(1 / 3)  # c sees 3
    assert ab.angle == pytest.approx(np.degrees(2 * np.arctan(0.5 / 10.0)))  # the median of depths 5, 10, 20
    assert ac.angle == pytest.approx(np.degrees(2 * np.arctan(0.5 / 10.0)))
    assert (bc.overlap, bc.angle) == (0.0, 0.0)


def test_select_pairs_applies_the_tests_in_order_with_inclusive_bounds():
    selection = PairSelection(min_shared=10, min_overlap=0.2, max_overlap=0.6, min_angle=2.0)
    candidates = [
        PairCovisibility(0, 1, 10, 0.2, 2.0),  # every bound met exactly
        PairCovisibility(0, 2, 50, 0.6, 30.0),
        PairCovisibility(0, 3, 9, 0.05, 0.5),  # fails all three: counted as shared
        PairCovisibility(1, 2, 50, 0.61, 0.5),  # fails overlap and angle: counted as overlap
        PairCovisibility(1, 3, 50, 0.19, 5.0),
        PairCovisibility(2, 3, 50, 0.4, 1.99),
    ]
    selected, rejected = select_pairs(candidates, selection)
    assert selected == candidates[:2]
    assert rejected == {"shared": 1, "overlap": 2, "angle": 1}


# ---------------------------------------------------------------------------------------------------------------
# the build, end to end, on a rendered scene with known cameras
# ---------------------------------------------------------------------------------------------------------------

WIDTH, HEIGHT = 320, 240  # write_scene's views, focal 0.9 * WIDTH, principal point centred
WIDE_BASELINE = PairSelection(max_overlap=1.0, min_angle=15.0)  # views 3+ apart on the arc (about 17 degrees)


@pytest.fixture(scope="module")
def posebench(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A benchmark of two scenes of one repository (a bare git directory): ``arc`` (validation: five 320 x 240 views)
    and ``arc3`` (test: views 0, 2, 4, with their true cameras as Strecha reference cameras), pooled from COLMAP's
    SIFT and RDN, checked against SIFT alone."""
    root = tmp_path_factory.mktemp("posebench")
    source = root / "source"
    centres = write_scene(source / "images", count=5, width=WIDTH, height=HEIGHT)
    K = np.array([[0.9 * WIDTH, 0.0, (WIDTH - 1) / 2], [0.0, 0.9 * WIDTH, (HEIGHT - 1) / 2], [0.0, 0.0, 1.0]])
    cameras = {
        f"cameras/view{i}.png.camera": _strecha(K, look_at(c).T, c, (WIDTH, HEIGHT)) for i, c in enumerate(centres)
    }
    _commit(source, cameras)
    repos = root / "repos"
    _bare_clone(source, repos)
    images = {path.name: git_blob_id(path.read_bytes()) for path in sorted((source / "images").iterdir())}
    three = {name: images[name] for name in ("view0.png", "view2.png", "view4.png")}
    reference = {
        "format": "strecha",
        "folder": "cameras",
        "files": {f"{name}.camera": git_blob_id(cameras[f"cameras/{name}.camera"]) for name in three},
    }
    sources = _source_list(
        {"arc": _scene(images), "arc3": _scene(three, reference=reference)}, {"validation": ["arc"], "test": ["arc3"]}
    )
    (root / "sources.json").write_text(json.dumps(sources, indent=1))
    rdn = RDNMatcher(build_rdn_feature(), refine_radius=0, unchecked_below=None)  # as rdn-kornia posebench makes it
    options = {
        "repos": repos,
        "sources": root / "sources.json",
        "pool": [SIFT, "rdn"],
        "check": [SIFT],
        "long_side": None,
        "selection": WIDE_BASELINE,
        "num_threads": 1,
        "settings": {SIFT: "COLMAP's SIFT", "rdn": rdn.settings},
        "progress": False,
    }
    members = {SIFT: None, "rdn": rdn}
    output = root / "benchmark"
    report = build_posebench(output, members, **options)
    truth = {f"view{index}.png": _look_at_pose(centre) for index, centre in enumerate(centres)}
    return {"output": output, "report": report, "truth": truth, "members": members, "options": options}


@pytest.mark.slow
def test_build_writes_loftr_s_layout_and_the_quality_report(posebench: dict):
    output, report = posebench["output"], posebench["report"]
    assert json.loads((output / "gt_quality.json").read_text()) == report
    for split, scene, count in (("validation", "arc", 5), ("test", "arc3", 3)):
        assert sorted(path.name for path in (output / "scene_info" / split).iterdir()) == [
            f"{scene}.npz",
            "megadepth_test_1500.txt",
        ]
        assert (output / "scene_info" / split / "megadepth_test_1500.txt").read_text() == f"{scene}.npz\n"
        assert len(list((output / "scenes" / scene / "images").iterdir())) == count  # undistorted
        assert pycolmap.Reconstruction(output / "scenes" / scene / "sparse").num_reg_images() == count
        quality = report["scenes"][scene]
        assert quality["split"] == split and quality["images"] == count and quality["excluded"] is None
        assert quality["ground_truth"]["registered_images"] == count
        assert quality["ground_truth"]["mean_reprojection_error"] < 1.0
        by_member = quality["ground_truth"]["observations_by_member"]
        assert set(by_member) == {SIFT, "rdn"} and min(by_member.values()) > 0.02  # both members' tracks are in it
        assert sum(by_member.values()) == pytest.approx(1.0)
        pairs = quality["pairs"]
        assert pairs["candidates"] == count * (count - 1) // 2
        assert pairs["selected"] + sum(pairs["rejected"].values()) == pairs["candidates"]
        assert pairs["rejected"]["angle"] > 0 and pairs["angle_deg"]["median"] >= WIDE_BASELINE.min_angle
        assert quality["check"]["pool"] == [SIFT] and quality["check"]["model"]["registered_images"] == count
        assert quality["check"]["auc"]["@5"] > 0.8  # SIFT alone finds the same poses: the check measures it
    assert report["scenes"]["arc"]["reference"] is None
    reference = report["scenes"]["arc3"]["reference"]  # the renderer's cameras, read from the Strecha files
    assert reference["missing"] == 0 and reference["auc"]["@5"] > 0.8
    assert reference["aligned"]["centre_error"]["max"] < 0.02
    assert report["settings"]["pool"] == [SIFT, "rdn"] and report["settings"]["split"] == {
        "validation": ["arc"],
        "test": ["arc3"],
    }


@pytest.mark.slow
@pytest.mark.parametrize("split", ["validation", "test"])
def test_megadepth1500_reads_the_build_with_the_renderer_s_relative_poses(posebench: dict, split: str):
    output, truth = posebench["output"], posebench["truth"]
    dataset = MegaDepth1500(root=output, scene_info=output / "scene_info" / split, max_size=None)
    scene = {"validation": "arc", "test": "arc3"}[split]
    assert len(dataset) == posebench["report"]["scenes"][scene]["pairs"]["selected"] > 0
    info = dataset.scenes[scene]
    for index, pair in enumerate(dataset):
        (i, j), overlap, _ = info["pair_infos"][index]
        name0, name1 = (Path(str(info["image_paths"][k])).name for k in (i, j))
        true = torch.from_numpy(truth[name1] @ np.linalg.inv(truth[name0]))
        rotation, translation = relative_pose_error(pair.T_0to1[:3, :3], pair.T_0to1[:3, 3], true[:3, :3], true[:3, 3])
        assert rotation < 1.0 and translation < 3.0, (name0, name1, rotation, translation)  # measured: < 0.2, < 0.3
        assert 0.0 < overlap <= 1.0
        for image, K in ((pair.image0, pair.K0), (pair.image1, pair.K1)):  # undistorted: a few pixels larger or smaller
            height, width = image.shape[-2:]
            assert abs(width - WIDTH) <= 8 and abs(height - HEIGHT) <= 8
            assert K[0, 0].item() == pytest.approx(0.9 * WIDTH, rel=0.03)  # COLMAP's estimate of the focal length
            assert K[:2, 2].tolist() == pytest.approx([(width - 1) / 2, (height - 1) / 2], abs=0.5)  # centred


@pytest.mark.slow
def test_a_rerun_keeps_the_built_scenes_and_other_settings_are_refused(posebench: dict, capsys):
    output, members, options = posebench["output"], posebench["members"], posebench["options"]
    written = {path: path.stat().st_mtime_ns for path in output.rglob("*") if path.is_file()}
    capsys.readouterr()
    report = build_posebench(output, members, **options)
    printed = capsys.readouterr().out
    assert "arc: built before, kept" in printed and "arc3: built before, kept" in printed
    assert "correspondences" not in printed  # nothing matched again
    assert report == posebench["report"]
    changed = [path for path, mtime in written.items() if path.stat().st_mtime_ns != mtime]
    assert [path.name for path in changed] == ["gt_quality.json"]  # rewritten with the same content
    with pytest.raises(FileExistsError, match=r"holds a posebench of other settings \(differing: \['seed'\]\)"):
        build_posebench(output, members, **{**options, "seed": 1})
    with pytest.raises(FileExistsError, match=r"differing: \['pool'\]"):
        build_posebench(output, members, **{**options, "pool": ["rdn"], "check": [SIFT]})


def test_build_refuses_bad_members_and_scenes_before_any_work(tmp_path: Path):
    output, repos = tmp_path / "benchmark", tmp_path / "repos"
    with pytest.raises(ValueError, match=r"the check pool \['sift'\] equals the pool"):
        build_posebench(output, {SIFT: None}, repos=repos, pool=[SIFT], check=[SIFT])
    with pytest.raises(ValueError, match=r"must be non-empty and name members of \['sift'\]"):
        build_posebench(output, {SIFT: None}, repos=repos, pool=[SIFT], check=["rdn"])
    with pytest.raises(ValueError, match=r"unknown posebench scenes \['nowhere'\]"):
        build_posebench(output, {SIFT: None, "rdn": None}, repos=repos, scenes=["nowhere"], check=["rdn"])
    with pytest.raises(FileNotFoundError, match="source repository .* not found"):
        build_posebench(output, {SIFT: None, "rdn": None}, repos=repos, check=["rdn"])
    foreign = tmp_path / "foreign"
    (foreign / "keep.txt").parent.mkdir()
    (foreign / "keep.txt").write_text("mine")
    sources, photos = tmp_path / "sources.json", {"a.png": b"a", "b.png": b"b", "c.png": b"c"}
    for name, data in photos.items():
        (repos / "owner+photos" / "images").mkdir(parents=True, exist_ok=True)
        (repos / "owner+photos" / "images" / name).write_bytes(data)
    scene = _scene({name: git_blob_id(data) for name, data in photos.items()})
    sources.write_text(json.dumps(_source_list({"s": scene}, {"test": ["s"]})))
    with pytest.raises(FileExistsError, match="is not an empty folder"):
        build_posebench(foreign, {SIFT: None, "rdn": None}, repos=repos, sources=sources, check=["rdn"])
    assert not output.exists() and [path.name for path in foreign.iterdir()] == ["keep.txt"]


def test_posebench_command_refuses_a_missing_repos_folder_in_one_line(tmp_path: Path, capsys):
    repos, output = tmp_path / "no-repos", tmp_path / "benchmark"
    argv = ["posebench", "--repos", str(repos), "--output", str(output), "--pool", SIFT, "rdn", "--check", SIFT]
    assert main([*argv, "--random-init", "1", "--no-progress"]) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: source repository") and error.count("\n") == 1
    assert str(repos) in error and "git clone" in error
    assert not output.exists()
