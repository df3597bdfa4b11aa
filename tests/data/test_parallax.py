"""Rendered parallax scenes: exact depth in the MegaDepth reader's conventions, reproducible builds, the layout the
MegaDepth pairs read, and the render command's refusals."""

import json
import math
import os

import numpy as np
import pytest
import torch
from PIL import Image

from rdn_kornia.data import MegaDepthPairDataset, depth_correspondences, read_depth, read_scene_info
from rdn_kornia.data.parallax import PlanarScene, look_at, open_renderer, render_parallax_dataset, view_overlap

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")  # what rdn-kornia render-scenes sets, before OpenGL loads
try:
    open_renderer((32, 32)).delete()
    RENDER_ERROR = None
except Exception as error:  # no pyrender, no OSMesa: CI installs both (.ci/run sets RDN_REQUIRE_RENDER)
    RENDER_ERROR = error
    if os.environ.get("RDN_REQUIRE_RENDER"):
        raise

needs_render = pytest.mark.skipif(RENDER_ERROR is not None, reason=f"cannot render here: {RENDER_ERROR}")


def photos(folder, count=3, size=(120, 160)):
    paths = []
    for index in range(count):
        path = folder / f"photo{index}.png"
        rng = np.random.default_rng(index)
        Image.fromarray((rng.random((*size, 3)) * 255).astype(np.uint8)).resize((size[1] * 2, size[0] * 2)).save(path)
        paths.append(path)
    return paths


def test_look_at_points_the_optical_axis_at_the_target():
    eye, target = np.array([1.0, 2.0, 1.5]), np.array([4.0, -1.0, 0.5])
    pose = look_at(eye, target, roll=0.2)
    camera = pose[:3, :3] @ target + pose[:3, 3]
    assert np.allclose(camera[:2], 0, atol=1e-9) and camera[2] == pytest.approx(np.linalg.norm(target - eye))
    assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12) and np.linalg.det(pose[:3, :3]) > 0
    level = look_at(eye, target)
    assert abs(np.linalg.inv(level[:3, :3])[2, 0]) < 1e-12  # the x axis is level without roll
    with pytest.raises(ValueError, match="vertical"):
        look_at(eye, eye + [0, 0, 1])


@needs_render
def test_rendered_depth_is_exact_in_the_readers_convention(tmp_path):
    """A tilted plane rendered by two cameras: depth matches the ray-plane intersection at every pixel centre
    (COLMAP intrinsics, top-left pixel centre at 0 inside the library), so depth correspondences land where the
    plane's own homography puts them."""
    from rdn_kornia.data.parallax import _render_view, _scene_graph

    height, width = 60, 80
    corners = np.array([[[-6, -4, 0], [6, -4, 0], [6, 4, 0], [-6, 4, 0]]], float)  # the plane z = 0
    scene = PlanarScene(corners, np.array([[[0, 0], [1, 0], [1, 1], [0, 1]]], float), np.array([0]))
    texture = Image.open(photos(tmp_path, 1)[0]).convert("RGB")
    K = np.array([[70.0, 0, width / 2], [0, 70.0, height / 2], [0, 0, 1]])
    poses = [look_at([0.3, -1.5, 3.0], [0.2, 0.1, 0]), look_at([1.5, -0.5, 2.0], [0, 0.4, 0], roll=0.1)]
    renderer = open_renderer((height, width))
    try:
        graph = _scene_graph(scene, [texture])
        views = [_render_view(renderer, graph, K, pose, np.random.default_rng(0)) for pose in poses]
    finally:
        renderer.delete()
    for (_, depth), pose in zip(views, poses):
        u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)  # pixel centres, corner convention
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
        R, t = pose[:3, :3], pose[:3, 3]
        centre, directions = -R.T @ t, rays @ R  # world directions (rows of R are the camera axes)
        z = -centre[2] / directions[..., 2]  # camera z of the hit, since rays have z = 1
        assert (depth > 0).all()
        assert np.abs(depth - z).max() < 1e-3 * z.max()  # a wrong half-pixel would be 2e-2 here
    (_, depth0), (_, depth1) = views
    T = poses[1] @ np.linalg.inv(poses[0])
    points0 = torch.tensor([[20.0, 15.0], [40.0, 30.0], [25.0, 40.0]], dtype=torch.float64)
    points1, valid = depth_correspondences(
        points0, torch.from_numpy(depth0).double(), torch.from_numpy(depth1).double(),
        torch.from_numpy(K), torch.from_numpy(K), torch.from_numpy(T),
    )  # fmt: skip
    assert valid.all()
    # the plane's homography: world points of the plane z = 0 are (X, Y, 0, 1)
    H0, H1 = (K @ pose[:3][:, [0, 1, 3]] for pose in poses)
    corner0 = np.c_[points0.numpy() + 0.5, np.ones(3)]
    projected = (H1 @ np.linalg.solve(H0, corner0.T)).T
    expected = projected[:, :2] / projected[:, 2:] - 0.5
    assert np.abs(points1.numpy() - expected).max() < 0.05


@needs_render
def test_a_build_is_reproducible_and_reads_as_megadepth(tmp_path):
    (tmp_path / "train").mkdir()
    (tmp_path / "val").mkdir()
    train, val = photos(tmp_path / "train", 3), photos(tmp_path / "val", 1)
    first = render_parallax_dataset(tmp_path / "a", train, val, train_scenes=2, val_scenes=1, views=3, size=(48, 64))
    second = render_parallax_dataset(tmp_path / "b", train, val, train_scenes=2, val_scenes=1, views=3, size=(48, 64))
    assert (first / "train_scenes.txt").read_text() == "train_0000\ntrain_0001\n"
    assert (first / "valid_scenes.txt").read_text() == "valid_0000\n"
    info = read_scene_info(first / "scene_info" / "train_0001.npz")
    again = read_scene_info(second / "scene_info" / "train_0001.npz")
    assert np.array_equal(info["poses"], again["poses"]) and np.array_equal(info["intrinsics"], again["intrinsics"])
    depth = read_depth(first / info["depth_paths"][2])
    assert torch.equal(depth, read_depth(second / info["depth_paths"][2]))
    image = Image.open(first / info["image_paths"][2])
    assert image.size == (64, 48) and depth.shape == (48, 64) and (depth > 0).float().mean() >= 0.5
    overlap = info["overlap_matrix"]
    assert np.allclose(overlap, overlap.T) and (np.diag(overlap) == -1).all()
    off_diagonal = overlap[~np.eye(3, dtype=bool)]
    assert ((off_diagonal >= 0) & (off_diagonal <= 1)).all() and off_diagonal.max() > 0.1  # the views share a target
    dataset = MegaDepthPairDataset(first, first / "train_scenes.txt", min_overlap=0.1, crop_size=32, pairs_per_scene=2)
    sample = dataset[0]
    assert sample["image0"].shape == (3, 32, 32) and sample["valid"].shape == sample["points0"].shape[:1]
    assert sample["valid"].any()


def test_overlap_counts_what_both_views_see_and_the_scale_between_them():
    """A wall 2 m in front of camera 0, seen by camera 1 from 4 m: camera 0's whole grid is seen again (at half the
    size), camera 1 sees camera 0's field in its middle quarter, and the scale ratio is 2. A camera turned away
    sees nothing of the other's."""
    K = np.array([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]])
    depths = [np.full((64, 64), 2.0, np.float32), np.full((64, 64), 4.0, np.float32)]
    back = np.stack([np.eye(4), np.eye(4)])
    back[1][2, 3] = 2.0  # camera 1 two metres behind camera 0
    overlap, ratio = view_overlap(depths, np.stack([K, K]), back)
    assert overlap[0, 1] == overlap[1, 0] == pytest.approx(0.25, abs=0.07) and ratio[0, 1] == pytest.approx(2.0)
    away = np.stack([np.eye(4), np.eye(4)])
    away[1][:3, :3] = np.array([[math.cos(2.0), 0, math.sin(2.0)], [0, 1, 0], [-math.sin(2.0), 0, math.cos(2.0)]])
    overlap, ratio = view_overlap([depths[0], depths[0]], np.stack([K, K]), away)
    assert overlap[0, 1] == 0.0 and ratio[0, 1] == 1.0
    with pytest.raises(ValueError, match="2 depth maps, 1 intrinsics"):
        view_overlap(depths, K[None], back)


def test_the_renderer_asks_for_osmesa(monkeypatch):
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    with pytest.raises(ImportError, match="PYOPENGL_PLATFORM=osmesa"):
        open_renderer((32, 32))


def test_a_build_refuses_a_folder_with_files_and_a_split_without_photos(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        render_parallax_dataset(tmp_path / "out", [tmp_path / "p.png"], [tmp_path / "p.png"])
    assert (tmp_path / "out" / "keep.txt").read_text() == "mine"
    with pytest.raises(ValueError, match="but no valid photos given"):
        render_parallax_dataset(tmp_path / "new", [tmp_path / "p.png"], [], val_scenes=2)
    with pytest.raises(ValueError, match="views must be >= 2"):
        render_parallax_dataset(tmp_path / "new", [tmp_path / "p.png"], [tmp_path / "p.png"], views=1)


@needs_render
def test_the_render_command_textures_validation_with_held_out_photos(tmp_path, capsys):
    from rdn_kornia.cli import main

    (tmp_path / "photos").mkdir()
    photos(tmp_path / "photos", 5)
    out = tmp_path / "scenes"
    args = ["render-scenes", str(out), "--photos", str(tmp_path / "photos"), "--scenes", "1", "--val-scenes", "1",
            "--views", "2", "--size", "48x64", "--no-progress"]  # fmt: skip
    assert main(args) == 0
    settings = json.loads((out / "parallax.json").read_text())
    assert len(settings["train_photos"]) == 4 and len(settings["val_photos"]) == 1
    assert not set(settings["train_photos"]) & set(settings["val_photos"])
    assert main(args) == 2  # the output holds files now: refused, named
    assert "not empty" in capsys.readouterr().err


def test_the_render_command_refuses_a_bad_size(tmp_path, capsys):
    from rdn_kornia.cli import main

    with pytest.raises(SystemExit) as exit:
        main(["render-scenes", str(tmp_path / "s"), "--photos", str(tmp_path), "--size", "48by64"])
    assert exit.value.code == 2 and "must be HxW" in capsys.readouterr().err
