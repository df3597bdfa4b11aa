"""MegaDepth pairs as prepared by D2-Net, with ground-truth correspondences from depth maps and camera poses.

On-disk layout (D2-Net's preprocessing; all paths inside a scene info are relative to the MegaDepth root)::

    <root>/scene_info/<scene>.npz       image_paths, depth_paths (entries may be None), intrinsics (3x3 K),
                                        poses (4x4 world-to-camera), overlap_matrix (-1 invalid),
                                        scale_ratio_matrix, angles, n_points3D, points3D_id_to_2D, ...
    <root>/Undistorted_SfM/<scene>/images/<name>.jpg
    <root>/phoenix/S6/zl548/MegaDepth_v1/<scene>/dense0/depths/<name>.h5     dataset /depth, 0 = unknown

Scene infos are read with :func:`~rdn_kornia.data.scene_info.read_scene_info`, which runs no code from them.

Pixel conventions: the intrinsics come from COLMAP, whose pixel coordinates put the top-left pixel *corner* at
``(0, 0)`` (D2-Net writes ``u = col + crop_offset + 0.5``). Inside the library, the top-left pixel *centre* is
``(0, 0)``; :func:`depth_correspondences` converts with :func:`~rdn_kornia.geometry.to_pixel_corner` right before
``K^-1`` and back with :func:`~rdn_kornia.geometry.from_pixel_corner` right after ``K``, and nowhere else. Depth
maps are indexed by pixel, so their sample positions are pixel centres, in our convention unchanged.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from ..geometry import from_pixel_corner, grid_points, to_pixel_corner
from ..image import read_image
from .homography import seeded_generator
from .scene_info import read_scene_info

__all__ = ["MegaDepthPairDataset", "depth_correspondences", "interpolate_depth", "read_depth", "read_scene_list"]

_SCENE_INFO_KEYS = ("image_paths", "depth_paths", "intrinsics", "poses", "overlap_matrix", "scale_ratio_matrix")


def interpolate_depth(depth: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear depth at ``points``, known only where all (up to) four neighbouring pixels have a depth > 0.

    As in D2-Net, the neighbours are ``floor`` and ``ceil`` of each coordinate, so a point on a pixel centre needs
    only that pixel, and one between pixels needs all four inside the map: a depth is never interpolated across a
    hole or a border.

    Args:
        depth: the depth map :math:`(H, W)`, 0 where unknown.
        points: positions ``(x, y)`` in pixels, :math:`(N, 2)`.

    Returns:
        ``(values, valid)``: depths :math:`(N,)` (0 where not valid) and booleans :math:`(N,)`.
    """
    height, width = depth.shape
    points = torch.nan_to_num(points.to(depth.dtype), nan=-1.0, posinf=-1.0, neginf=-1.0)
    x, y = points.unbind(-1)
    left, top, right, bottom = x.floor(), y.floor(), x.ceil(), y.ceil()
    valid = (left >= 0) & (top >= 0) & (right <= width - 1) & (bottom <= height - 1)

    def at(row: torch.Tensor, col: torch.Tensor) -> torch.Tensor:
        return depth[row.clamp(0, height - 1).long(), col.clamp(0, width - 1).long()]

    top_left, top_right, bottom_left, bottom_right = at(top, left), at(top, right), at(bottom, left), at(bottom, right)
    valid &= (top_left > 0) & (top_right > 0) & (bottom_left > 0) & (bottom_right > 0)
    dx, dy = x - left, y - top
    values = (top_left * (1 - dx) + top_right * dx) * (1 - dy) + (bottom_left * (1 - dx) + bottom_right * dx) * dy
    return torch.where(valid, values, torch.zeros_like(values)), valid


def depth_correspondences(
    points0: torch.Tensor,
    depth0: torch.Tensor,
    depth1: torch.Tensor,
    K0: torch.Tensor,
    K1: torch.Tensor,
    T_0to1: torch.Tensor,
    max_depth_error: float = 0.05,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where points of image 0 land in image 1, from image 0's depth, checked against image 1's depth (D2-Net).

    A point is valid when its depth in image 0 is known (:func:`interpolate_depth`), it is in front of camera 1,
    its projection has a known depth in image 1, and that depth agrees with the projected one within
    ``max_depth_error`` (absolute, in SfM units): the last test rejects points hidden from camera 1.

    Args:
        points0: points ``(x, y)`` of image 0, kornia's convention (top-left pixel centre at 0), :math:`(N, 2)`.
        depth0: the depth map of image 0, :math:`(H_0, W_0)`, 0 where unknown.
        depth1: the depth map of image 1, :math:`(H_1, W_1)`, 0 where unknown.
        K0: the intrinsics :math:`(3, 3)` of image 0 in COLMAP's convention (top-left pixel corner at 0).
        K1: the intrinsics :math:`(3, 3)` of image 1 in COLMAP's convention.
        T_0to1: camera 0 to camera 1 coordinates, ``pose1 @ inv(pose0)``, :math:`(4, 4)`.
        max_depth_error: the largest accepted difference between projected and measured depth in image 1.

    Returns:
        ``(points1, valid)``: points of image 1 in kornia's convention :math:`(N, 2)` (``(-1, -1)`` where not
        valid: a projection without a depth means nothing) and booleans :math:`(N,)`. Computed in the dtype of
        ``depth0``; use float64 for real SfM poses, whose translations are large.
    """
    dtype = depth0.dtype
    K0, K1, T_0to1 = K0.to(dtype), K1.to(dtype), T_0to1.to(dtype)
    z0, valid = interpolate_depth(depth0, points0)
    pixels0 = torch.cat([to_pixel_corner(points0.to(dtype)), torch.ones_like(z0)[:, None]], dim=-1)
    camera0 = (pixels0 @ torch.linalg.inv(K0).T) * z0[:, None]
    camera1 = camera0 @ T_0to1[:3, :3].T + T_0to1[:3, 3]
    z1 = camera1[:, 2]
    in_front = z1 > 0
    pixels1 = camera1 @ K1.T
    points1 = from_pixel_corner(pixels1[:, :2] / torch.where(in_front, z1, torch.ones_like(z1))[:, None])
    measured_z1, known1 = interpolate_depth(depth1.to(dtype), points1)
    valid &= in_front & known1 & ((z1 - measured_z1).abs() < max_depth_error)
    return torch.where(valid[:, None], points1, torch.full_like(points1, -1.0)), valid


def read_depth(path: str | Path) -> torch.Tensor:
    """Read a MegaDepth depth map (HDF5 dataset ``/depth``) as :math:`(H, W)` float32, 0 where unknown.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not an HDF5 file with a 2-D ``/depth`` dataset.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"depth file not found: {path}")
    try:
        with h5py.File(path, "r") as file:
            depth = np.asarray(file["depth"], dtype=np.float32)
    except (OSError, KeyError, TypeError, ValueError) as error:
        raise ValueError(f"cannot read depth map {path}: {error}") from error
    if depth.ndim != 2:
        raise ValueError(f"depth map {path} must be 2-D, got shape {depth.shape}")
    return torch.from_numpy(depth)


def read_scene_list(scene_list: str | Path | Sequence[str]) -> list[str]:
    """Scene names from a list file such as D2-Net's ``train_scenes.txt`` (one per line), or from a list of names."""
    if isinstance(scene_list, (str, Path)):
        path = Path(scene_list)
        if not path.is_file():
            raise FileNotFoundError(f"scene list not found: {path}")
        names = [line.strip() for line in path.read_text().splitlines() if line.strip()]
        if not names:
            raise ValueError(f"scene list {path} names no scene")
        return names
    names = [str(name) for name in scene_list]
    if not names:
        raise ValueError("scene_list is empty")
    return names


@dataclass
class _Scene:
    name: str
    image_paths: np.ndarray  # (N,) object: str or None
    depth_paths: np.ndarray  # (N,) object: str or None
    intrinsics: np.ndarray  # (N,) of (3, 3)
    poses: np.ndarray  # (N,) of (4, 4)
    candidates: np.ndarray  # (P, 2) image index pairs that pass the overlap and scale filters


def _crop(image: torch.Tensor, x: int, y: int, size: int) -> torch.Tensor:
    """The ``size`` x ``size`` window of ``image`` :math:`(C, H, W)` at ``(x, y)``, zero-padded beyond the image."""
    window = image[..., y : y + size, x : x + size]
    out = window.new_zeros((*image.shape[:-2], size, size))
    out[..., : window.shape[-2], : window.shape[-1]] = window
    return out


def _crop_offset(centre: torch.Tensor, height: int, width: int, size: int) -> tuple[int, int]:
    """Top-left corner of a window of ``size`` centred on ``centre`` ``(x, y)``, moved inside the image."""
    x = min(max(round(float(centre[0])) - size // 2, 0), max(width - size, 0))
    y = min(max(round(float(centre[1])) - size // 2, 0), max(height - size, 0))
    return x, y


class MegaDepthPairDataset(Dataset):
    """Image pairs of MegaDepth scenes with depth-checked correspondences on an anchor grid (D2-Net's recipe).

    Pairs are the image pairs whose overlap is in ``[min_overlap, max_overlap]`` and scale ratio at most
    ``max_scale_ratio``; every epoch draws ``pairs_per_scene`` of them per scene (without repetition where a scene
    has that many), fixed by ``(seed, epoch)``: a validation set is the same every time, a training set changes
    with :meth:`set_epoch` (the training data module's sampler calls it every epoch).

    Each sample crops both images to ``crop_size`` around one shared scene point: a random correspondence, found
    on the anchor grid of the full image 0 with :func:`depth_correspondences`, is the centre of both crops (moved
    inside each image; an image smaller than the crop is zero-padded at the right and bottom). Then the anchor
    grid of crop 0 is matched into crop 1; an anchor is valid if :func:`depth_correspondences` accepts it and it
    lands inside crop 1's image content.

    Args:
        root: the MegaDepth root (the folder that holds ``Undistorted_SfM`` and ``phoenix``).
        scene_list: a scene list file (one scene name per line, as D2-Net's ``train_scenes.txt``) or names.
        scene_info_dir: the folder of ``<scene>.npz`` scene infos; default ``<root>/scene_info``.
        min_overlap: the smallest overlap of a pair.
        max_overlap: the largest overlap of a pair.
        max_scale_ratio: the largest scale ratio of a pair (``inf``: no limit, D2-Net's default).
        pairs_per_scene: pairs drawn per scene and epoch.
        crop_size: the side ``S`` of both crops.
        loss_stride: the spacing of the anchor grid ``points0``.
        max_depth_error: see :func:`depth_correspondences`.
        seed: the seed of all draws.
        skip_missing: on a missing scene info, image or depth file, or an unreadable one, warn, count it in
            :attr:`skipped` and go on (a sample is replaced by the next readable pair) instead of raising. In
            data loader workers the count grows in each worker's copy of the dataset.

    Each sample is a dict:
        - ``image0``, ``image1``: :math:`(3, S, S)` float32 in [0, 1].
        - ``points0``: :math:`(M, 2)` float32, the anchor grid of crop 0.
        - ``points1``: :math:`(M, 2)` float32, where the anchors land in crop 1 (``(-1, -1)`` where not valid).
        - ``valid``: :math:`(M,)` bool.
    """

    def __init__(
        self,
        root: str | Path,
        scene_list: str | Path | Sequence[str],
        scene_info_dir: str | Path | None = None,
        min_overlap: float = 0.5,
        max_overlap: float = 1.0,
        max_scale_ratio: float = math.inf,
        pairs_per_scene: int = 100,
        crop_size: int = 256,
        loss_stride: int = 8,
        max_depth_error: float = 0.05,
        seed: int = 0,
        skip_missing: bool = False,
    ) -> None:
        if pairs_per_scene < 1:
            raise ValueError(f"pairs_per_scene must be >= 1, got {pairs_per_scene}")
        self.root = Path(root)
        self.scene_info_dir = Path(scene_info_dir) if scene_info_dir is not None else self.root / "scene_info"
        self.min_overlap = min_overlap
        self.max_overlap = max_overlap
        self.max_scale_ratio = max_scale_ratio
        self.pairs_per_scene = pairs_per_scene
        self.crop_size = crop_size
        self.loss_stride = loss_stride
        self.max_depth_error = max_depth_error
        self.seed = seed
        self.skip_missing = skip_missing
        self.skipped = 0
        self.points0 = grid_points(crop_size, crop_size, loss_stride)

        names = read_scene_list(scene_list)
        scenes = [self._load_scene(name) for name in names]
        self.scenes = [scene for scene in scenes if scene is not None and len(scene.candidates)]
        if not self.scenes:
            raise ValueError(
                f"no image pair with overlap in [{min_overlap}, {max_overlap}] and scale ratio <= {max_scale_ratio} "
                f"in the {len(names)} scene(s) {names[:5]}{'...' if len(names) > 5 else ''} of {self.scene_info_dir}"
            )
        self.set_epoch(0)

    def _skip_or_raise(self, error: Exception) -> None:
        if not self.skip_missing:
            raise error
        self.skipped += 1
        warnings.warn(f"skipped: {error}", stacklevel=3)

    def _load_scene(self, name: str) -> _Scene | None:
        try:
            # only the keys that pair selection and geometry need: points3D_id_to_2D of a real scene is large
            arrays = read_scene_info(self.scene_info_dir / f"{name}.npz", _SCENE_INFO_KEYS)
        except (OSError, ValueError) as error:
            self._skip_or_raise(error)
            return None
        overlap, scale_ratio = arrays["overlap_matrix"], arrays["scale_ratio_matrix"]
        paths = zip(arrays["image_paths"], arrays["depth_paths"])
        has_files = np.array([image is not None and depth is not None for image, depth in paths], dtype=bool)
        keep = (overlap >= self.min_overlap) & (overlap <= self.max_overlap) & (scale_ratio <= self.max_scale_ratio)
        keep &= has_files[:, None] & has_files[None, :] & ~np.eye(len(overlap), dtype=bool)
        return _Scene(
            name=name,
            image_paths=arrays["image_paths"],
            depth_paths=arrays["depth_paths"],
            intrinsics=arrays["intrinsics"],
            poses=arrays["poses"],
            candidates=np.argwhere(keep),
        )

    def set_epoch(self, epoch: int) -> None:
        """Draw the pairs of ``epoch`` (and their crops) from now on."""
        self.epoch = epoch
        rng = np.random.default_rng([self.seed, epoch])
        pairs = []
        for scene_index, scene in enumerate(self.scenes):
            count = len(scene.candidates)
            chosen = rng.choice(count, self.pairs_per_scene, replace=count < self.pairs_per_scene)
            pairs += [(scene_index, int(i), int(j)) for i, j in scene.candidates[chosen]]
        self._pairs = pairs

    @property
    def pairs(self) -> list[tuple[str, int, int]]:
        """The pairs of the current epoch as ``(scene, image index 0, image index 1)``, in sample order."""
        return [(self.scenes[scene].name, i, j) for scene, i, j in self._pairs]

    def __len__(self) -> int:
        return len(self._pairs)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} pairs")
        for attempt in range(len(self)):
            scene_index, i, j = self._pairs[(index + attempt) % len(self)]
            scene = self.scenes[scene_index]
            try:
                views = [self._read_view(scene, i), self._read_view(scene, j)]
            except (OSError, ValueError) as error:  # every reader names its file
                self._skip_or_raise(error)
                continue
            return self._sample(views, scene, i, j, seeded_generator(self.seed, self.epoch, index))
        raise RuntimeError(f"no readable pair among the {len(self)} pairs of {self.root}")

    def _read_view(self, scene: _Scene, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        image_path = self.root / str(scene.image_paths[index])
        depth_path = self.root / str(scene.depth_paths[index])
        image, depth = read_image(image_path)[0], read_depth(depth_path)
        if image.shape[-2:] != depth.shape:
            raise ValueError(
                f"depth map {depth_path} is {tuple(depth.shape)} but image {image_path} is {tuple(image.shape[-2:])}"
            )
        return image, depth

    def _sample(
        self,
        views: list[tuple[torch.Tensor, torch.Tensor]],
        scene: _Scene,
        i: int,
        j: int,
        generator: torch.Generator,
    ) -> dict[str, torch.Tensor]:
        (image0, depth0), (image1, depth1) = views
        # float64: SfM translations are large, and float32 would cost sub-pixel accuracy far from the origin.
        K0, K1 = (torch.as_tensor(np.asarray(scene.intrinsics[k], dtype=np.float64)) for k in (i, j))
        pose0, pose1 = (torch.as_tensor(np.asarray(scene.poses[k], dtype=np.float64)) for k in (i, j))
        T_0to1 = pose1 @ torch.linalg.inv(pose0)
        depth0, depth1 = depth0.double(), depth1.double()

        def match(points0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return depth_correspondences(points0, depth0, depth1, K0, K1, T_0to1, self.max_depth_error)

        (height0, width0), (height1, width1) = depth0.shape, depth1.shape
        full_points0 = grid_points(height0, width0, self.loss_stride, dtype=torch.float64)
        full_points1, shared = match(full_points0)
        if shared.any():
            pick = int(torch.randint(int(shared.sum()), (1,), generator=generator))
            centre0, centre1 = full_points0[shared][pick], full_points1[shared][pick]
        else:  # no shared point found: centred crops, whose few or no correspondences the loss then skips
            centre0 = torch.tensor([(width0 - 1) / 2, (height0 - 1) / 2])
            centre1 = torch.tensor([(width1 - 1) / 2, (height1 - 1) / 2])
        x0, y0 = _crop_offset(centre0, height0, width0, self.crop_size)
        x1, y1 = _crop_offset(centre1, height1, width1, self.crop_size)

        offset0 = torch.tensor([x0, y0], dtype=torch.float64)
        offset1 = torch.tensor([x1, y1], dtype=torch.float64)
        points1, valid = match(self.points0.double() + offset0)
        points1 = points1 - offset1
        x, y = points1.unbind(-1)
        valid &= (x >= 0) & (x <= self.crop_size - 1) & (y >= 0) & (y <= self.crop_size - 1)
        return {
            "image0": _crop(image0, x0, y0, self.crop_size),
            "image1": _crop(image1, x1, y1, self.crop_size),
            "points0": self.points0.clone(),
            "points1": torch.where(valid[:, None], points1, torch.full_like(points1, -1.0)).float(),
            "valid": valid,
        }
