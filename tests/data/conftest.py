"""Fixtures of the data tests: small synthetic photos, image folders, and a MegaDepth scene in D2-Net's layout."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from PIL import Image


def smooth_texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A colour texture of sinusoids (periods 9 to 23 units), smooth enough for bilinear sampling: (..., 3)."""
    channels = [
        0.5 + 0.25 * np.sin(2 * np.pi * x / 13.0) + 0.2 * np.cos(2 * np.pi * y / 9.0),
        0.5 + 0.3 * np.sin(2 * np.pi * (x + y) / 17.0),
        0.5 + 0.2 * np.cos(2 * np.pi * x / 23.0) * np.sin(2 * np.pi * y / 11.0),
    ]
    return np.clip(np.stack(channels, axis=-1), 0.0, 1.0)


@pytest.fixture
def smooth_image() -> torch.Tensor:
    """A smooth textured photo (3, 96, 128) in [0, 1]."""
    y, x = np.mgrid[0:96, 0:128].astype(np.float64)
    return torch.from_numpy(smooth_texture(x, y)).permute(2, 0, 1).float()


@pytest.fixture
def coordinate_image() -> torch.Tensor:
    """A photo (3, 120, 160) whose channels are x / 159, y / 119 and 1/2: bilinear sampling of it is exact."""
    y, x = torch.meshgrid(torch.arange(120.0), torch.arange(160.0), indexing="ij")
    return torch.stack([x / 159.0, y / 119.0, torch.full_like(x, 0.5)])


@pytest.fixture
def image_folder(tmp_path: Path) -> Path:
    """A folder tree with a PNG, a JPEG and an upper-case .JPEG in nested folders, and a text file."""
    root = tmp_path / "photos"
    (root / "a" / "b").mkdir(parents=True)
    y, x = np.mgrid[0:80, 0:100].astype(np.float64)
    pixels = (smooth_texture(x, y) * 255).astype(np.uint8)
    Image.fromarray(pixels).save(root / "top.png")
    Image.fromarray(pixels[:, ::-1]).save(root / "a" / "middle.jpg", quality=95)
    Image.fromarray(pixels[::-1]).save(root / "a" / "b" / "deep.JPEG", quality=95)
    (root / "a" / "notes.txt").write_text("not an image")
    return root


def rotation_y(degrees: float) -> np.ndarray:
    angle = math.radians(degrees)
    return np.array([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]])


@dataclass
class PlaneScene:
    """Two cameras looking at a textured plane, written to disk exactly as D2-Net's MegaDepth preprocessing does.

    World points X on the plane satisfy ``normal . X = offset``. Intrinsics are COLMAP's (pixel corner at 0).
    """

    root: Path
    name: str
    height: int
    width: int
    intrinsics: np.ndarray  # (2, 3, 3)
    poses: np.ndarray  # (2, 4, 4) world to camera
    normal: np.ndarray
    offset: float
    image_paths: list[str]
    depth_paths: list[str]

    def ray_hit(self, camera: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points on the plane seen at kornia-convention ``points`` (N, 2) of ``camera``, and their depth."""
        pixels = np.concatenate([points + 0.5, np.ones((len(points), 1))], axis=1)  # COLMAP: pixel corner at 0
        rays = pixels @ np.linalg.inv(self.intrinsics[camera]).T  # camera coordinates at depth 1
        rotation, translation = self.poses[camera][:3, :3], self.poses[camera][:3, 3]
        centre = -rotation.T @ translation
        directions = rays @ rotation  # R^T d, per row
        depth = (self.offset - self.normal @ centre) / (directions @ self.normal)
        return centre + depth[:, None] * directions, depth

    def project(self, camera: int, world: np.ndarray) -> np.ndarray:
        """Kornia-convention pixels of world points (N, 3) in ``camera``."""
        local = world @ self.poses[camera][:3, :3].T + self.poses[camera][:3, 3]
        pixels = local @ self.intrinsics[camera].T
        return pixels[:, :2] / pixels[:, 2:] - 0.5

    def expected_points1(self, points0: np.ndarray) -> np.ndarray:
        """The analytic correspondences in image 1 of kornia-convention points (N, 2) of image 0."""
        return self.project(1, self.ray_hit(0, points0)[0])

    def depth_path(self, camera: int) -> Path:
        return self.root / self.depth_paths[camera]

    def image_path(self, camera: int) -> Path:
        return self.root / self.image_paths[camera]

    def read_depth(self, camera: int) -> np.ndarray:
        with h5py.File(self.depth_path(camera), "r") as file:
            return np.asarray(file["depth"])

    def write_depth(self, camera: int, depth: np.ndarray) -> None:
        with h5py.File(self.depth_path(camera), "w") as file:
            file.create_dataset("depth", data=depth.astype(np.float32))


def _texture_on_plane(world: np.ndarray) -> np.ndarray:
    # 1 world unit is about 30 px at the cameras' distance: periods of 9 to 23 units / 30 are too fine, so scale up.
    return smooth_texture(world[..., 0] * 30.0, world[..., 1] * 30.0)


def write_plane_scene(root: Path, name: str = "0000", height: int = 96, width: int = 128) -> PlaneScene:
    """Render the two-camera plane scene into ``root`` in D2-Net's layout and return its geometry."""
    focal = 120.0
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])
    # Camera 1 sits to the right, closer to the plane and turned back towards it: parallax, scale change, rotation.
    rotation1 = rotation_y(8.0)
    centre1 = np.array([0.5, 0.1, 0.6])
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1][:3, :3] = rotation1
    poses[1][:3, 3] = -rotation1 @ centre1
    normal = np.array([0.0, -0.25, 1.0]) / np.linalg.norm([0.0, -0.25, 1.0])
    scene = PlaneScene(
        root=root,
        name=name,
        height=height,
        width=width,
        intrinsics=np.stack([K, K]),
        poses=poses,
        normal=normal,
        offset=4.0 * normal[2],
        image_paths=[f"Undistorted_SfM/{name}/images/{k:04d}.jpg" for k in range(2)],
        depth_paths=[f"phoenix/S6/zl548/MegaDepth_v1/{name}/dense0/depths/{k:04d}.h5" for k in range(2)],
    )
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    pixel_centres = np.stack([x.ravel(), y.ravel()], axis=1)
    for camera in range(2):
        world, depth = scene.ray_hit(camera, pixel_centres)
        image = (_texture_on_plane(world).reshape(height, width, 3) * 255).round().astype(np.uint8)
        scene.image_path(camera).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(image).save(scene.image_path(camera), quality=98)
        scene.depth_path(camera).parent.mkdir(parents=True, exist_ok=True)
        scene.write_depth(camera, depth.reshape(height, width))

    # The remaining keys as D2-Net writes them, from a few plane points seen by both cameras.
    world_points = scene.ray_hit(0, np.array([[20.0, 20.0], [60.0, 50.0], [100.0, 70.0]]))[0]
    points3D_id_to_2D = np.array(
        [{k: scene.project(c, world_points[k : k + 1])[0] + 0.5 for k in range(3)} for c in range(2)], dtype=object
    )
    points3D_id_to_ndepth = np.array([{k: 1.0 for k in range(3)} for _ in range(2)], dtype=object)
    (root / "scene_info").mkdir(parents=True, exist_ok=True)
    np.savez(
        root / "scene_info" / f"{name}.npz",
        image_paths=np.array(scene.image_paths, dtype=object),
        depth_paths=np.array(scene.depth_paths, dtype=object),
        intrinsics=scene.intrinsics,
        poses=scene.poses,
        overlap_matrix=np.array([[-1.0, 0.8], [0.7, -1.0]]),
        scale_ratio_matrix=np.array([[1.0, 1.2], [1.2, 1.0]]),
        angles=np.array([[0.0, 8.0], [8.0, 0.0]]),
        n_points3D=np.array([3, 3]),
        points3D_id_to_2D=points3D_id_to_2D,
        points3D_id_to_ndepth=points3D_id_to_ndepth,
    )
    return scene


@pytest.fixture
def plane_scene(tmp_path: Path) -> PlaneScene:
    """A freshly written two-image MegaDepth scene ``0000`` of 96 x 128 images under ``tmp_path / 'megadepth'``."""
    return write_plane_scene(tmp_path / "megadepth")


@pytest.fixture
def make_plane_scene():
    """:func:`write_plane_scene`, for tests that need several scenes or other sizes."""
    return write_plane_scene


def _sample_at(image: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Bilinear colours (N, 3) of ``image`` (3, H, W) at kornia-convention ``points`` (N, 2)."""
    height, width = image.shape[-2:]
    scale = torch.tensor([2.0 / (width - 1), 2.0 / (height - 1)])
    grid = (points.float() * scale - 1.0)[None, None]
    return torch.nn.functional.grid_sample(image[None], grid, align_corners=True)[0, :, 0].T


@pytest.fixture
def sample_at():
    """``sample_at(image (3, H, W), points (N, 2)) -> (N, 3)``: bilinear sampling in kornia's pixel convention."""
    return _sample_at
