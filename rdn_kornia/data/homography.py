"""Training pairs from single photos: a crop and a randomly warped, photometrically changed view of it.

Every pair comes out of :func:`sample_homography_pair`, the one code path that the training dataset and the
evaluation's fixed benchmark pairs share. Randomness comes only from the ``torch.Generator`` it is given, so a pair
is fixed by its seed; :class:`HomographyPairDataset` derives that seed from ``(seed, epoch, index)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
from kornia import augmentation
from kornia.geometry import get_perspective_transform, transform_points, warp_perspective
from kornia.geometry.transform import resize
from torch import nn
from torch.utils.data import Dataset

from ..geometry import grid_points
from ..image import list_images, read_image
from .builtin import builtin_images
from .illumination import ILLUMINATION_EFFECTS, illumination_change

__all__ = [
    "HomographyPairDataset",
    "homography_correspondences",
    "list_images",
    "photometric_augmentation",
    "random_homography",
    "sample_homography_pair",
    "seeded_generator",
    "split_evenly",
    "VAL_FRACTION",
]


def random_homography(
    height: int,
    width: int,
    generator: torch.Generator | None = None,
    max_angle_deg: float = 30.0,
    scale_range: tuple[float, float] = (0.7, 1.4),
    perspective: float = 0.2,
    max_corner_shift: float = 0.05,
    max_translation: float = 0.1,
) -> torch.Tensor:
    """A random homography of an image of ``height`` x ``width`` pixels, built from where its corners go.

    The corners are tilted (one pair of opposite edges shortened, the other lengthened, by up to ``perspective`` of
    their length: a random out-of-plane rotation), rotated by up to ``max_angle_deg`` and scaled by a factor drawn
    log-uniformly from ``scale_range`` about the image centre, then each corner is moved by up to
    ``max_corner_shift`` and all of them by up to ``max_translation`` of the image size. Drawing corners rather than
    matrix entries keeps every sample a valid, non-degenerate view of the whole image.

    Args:
        height: image height in pixels.
        width: image width in pixels.
        generator: the source of randomness; ``None`` uses torch's global generator.
        max_angle_deg: the largest in-plane rotation in degrees.
        scale_range: the smallest and largest zoom factor (> 1 zooms in).
        perspective: the largest relative change of an edge's length by the tilt, in [0, 1).
        max_corner_shift: the largest independent move of each corner, as a fraction of the image size.
        max_translation: the largest shift of the whole image, as a fraction of the image size.

    Returns:
        The homography :math:`(3, 3)` (float32) from pixels of the image to pixels of its warped view.

    Example:
        >>> H = random_homography(256, 256, torch.Generator().manual_seed(0))
        >>> H.shape
        torch.Size([3, 3])
    """
    if not 0 < scale_range[0] <= scale_range[1]:
        raise ValueError(f"scale_range must be (low, high) with 0 < low <= high, got {scale_range}")
    if not 0 <= perspective < 1:
        raise ValueError(f"perspective must be in [0, 1), got {perspective}")

    def uniform(low: float, high: float, size: tuple[int, ...] = ()) -> torch.Tensor:
        return low + (high - low) * torch.rand(size, generator=generator, dtype=torch.float64)

    size = torch.tensor([width - 1.0, height - 1.0], dtype=torch.float64)
    corners = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], dtype=torch.float64) * size
    centred = corners - size / 2

    tilt = uniform(-perspective, perspective)
    tilt_axis = int(torch.randint(2, (1,), generator=generator))  # which edges shrink: horizontal or vertical ones
    centred[:, 1 - tilt_axis] *= 1 - tilt * torch.sign(centred[:, tilt_axis])

    angle = math.radians(float(uniform(-max_angle_deg, max_angle_deg)))
    scale = math.exp(float(uniform(math.log(scale_range[0]), math.log(scale_range[1]))))
    cos, sin = math.cos(angle), math.sin(angle)
    rotation = torch.tensor([[cos, -sin], [sin, cos]], dtype=torch.float64)
    warped = size / 2 + scale * centred @ rotation.T
    warped = warped + uniform(-max_corner_shift, max_corner_shift, (4, 2)) * size
    warped = warped + uniform(-max_translation, max_translation, (2,)) * size
    return get_perspective_transform(corners[None], warped[None])[0].float()


@lru_cache(maxsize=1)
def photometric_augmentation() -> nn.Module:
    """The photometric change of one view: brightness, contrast, gamma, then sometimes blur and sensor noise.

    The module is built once and shared: its random draws come from torch's global generator.

    Returns:
        A module mapping images :math:`(B, 3, H, W)` in [0, 1] to images of the same shape (not yet clamped).
    """
    return nn.Sequential(
        augmentation.ColorJitter(brightness=0.3, contrast=0.3, p=1.0),
        augmentation.RandomGamma(gamma=(0.7, 1.4), p=1.0),
        augmentation.RandomGaussianBlur(kernel_size=(5, 5), sigma=(0.1, 1.2), p=0.3),
        augmentation.RandomGaussianNoise(std=0.02, p=0.3),
    )


def _augment(image: torch.Tensor, augment: nn.Module, generator: torch.Generator | None) -> torch.Tensor:
    # kornia.augmentation draws from torch's global generator: reseed it from ours inside a fork so that the change
    # is fixed by our generator and nobody else's random stream moves. Only the CPU generator is touched.
    seed = int(torch.randint(2**62, (1,), generator=generator))
    with torch.random.fork_rng(devices=[]):
        torch.default_generator.manual_seed(seed)
        return augment(image[None])[0].clamp(0.0, 1.0)


def _change_view(image: torch.Tensor, generator: torch.Generator | None, illumination: float) -> torch.Tensor:
    """One view's photometric change: :func:`illumination_change` with probability ``illumination``, else the mild one.

    Nothing extra is drawn when ``illumination`` is 0, so a seed's pairs are the same as without the option.
    """
    if illumination > 0 and float(torch.rand((), generator=generator, dtype=torch.float64)) < illumination:
        effect = ILLUMINATION_EFFECTS[int(torch.randint(len(ILLUMINATION_EFFECTS), (), generator=generator))]
        return illumination_change(image, effect, generator)
    return _augment(image, photometric_augmentation(), generator)


def _cover(image: torch.Tensor, crop_size: int) -> torch.Tensor:
    """Enlarge ``image`` (keeping its aspect) just enough for a crop of ``crop_size`` to fit; leave it otherwise."""
    height, width = image.shape[-2:]
    factor = crop_size / min(height, width)
    if factor <= 1:
        return image
    size = (max(crop_size, math.ceil(height * factor)), max(crop_size, math.ceil(width * factor)))
    return resize(image[None], size, interpolation="bilinear", align_corners=True)[0]


def sample_homography_pair(
    image: torch.Tensor,
    crop_size: int = 256,
    generator: torch.Generator | None = None,
    photometric: bool = True,
    illumination: float = 0.0,
    **homography: float | tuple[float, float],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A crop of ``image`` and a view of the same place under a random homography, with their ground truth.

    ``image0`` is a random ``crop_size`` crop of ``image`` (enlarged first if it is smaller than that). ``image1``
    is ``image`` warped by :func:`random_homography` about that crop, so pixels that leave the crop still show the
    photo where it has them (zeros beyond its border). Each view then gets its own photometric change if asked.

    Args:
        image: the photo :math:`(3, H, W)`, float in [0, 1].
        crop_size: the side ``S`` of both views.
        generator: the only source of randomness; ``None`` uses torch's global generator.
        photometric: whether each view gets a photometric change: :func:`photometric_augmentation`, or with
            probability ``illumination`` the strong :func:`~rdn_kornia.data.illumination.illumination_change`.
        illumination: the probability, per view, of the strong change (the real-photo benchmark's range).
        **homography: keyword arguments of :func:`random_homography` (``max_angle_deg``, ``scale_range``, ...).

    Returns:
        ``(image0, image1, H_0to1)``: views :math:`(3, S, S)` in [0, 1] and the homography :math:`(3, 3)` mapping
        pixels ``(x, y)`` of ``image0`` to pixels of ``image1`` (kornia's pixel-centre convention).

    Example:
        >>> image0, image1, H = sample_homography_pair(torch.rand(3, 300, 400), 128, torch.Generator().manual_seed(0))
        >>> image0.shape, image1.shape, H.shape
        (torch.Size([3, 128, 128]), torch.Size([3, 128, 128]), torch.Size([3, 3]))
    """
    if image.ndim != 3 or image.shape[0] != 3 or not image.is_floating_point():
        raise ValueError(f"image must be a float tensor (3, H, W) in [0, 1], got {image.dtype} {tuple(image.shape)}")
    if not 0 <= illumination <= 1:
        raise ValueError(f"illumination must be a probability in [0, 1], got {illumination}")
    image = _cover(image, crop_size)
    height, width = image.shape[-2:]
    x0 = int(torch.randint(width - crop_size + 1, (1,), generator=generator))
    y0 = int(torch.randint(height - crop_size + 1, (1,), generator=generator))
    image0 = image[:, y0 : y0 + crop_size, x0 : x0 + crop_size]

    H_0to1 = random_homography(crop_size, crop_size, generator, **homography)
    # image1(H p) = image0(p) = image(p + offset): warp the whole photo with H after moving the crop to the origin.
    to_crop = torch.tensor([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    image1 = warp_perspective(image[None], (H_0to1 @ to_crop)[None], (crop_size, crop_size), align_corners=True)[0]

    if photometric:
        image0 = _change_view(image0, generator, illumination)
        image1 = _change_view(image1, generator, illumination)
    return image0.contiguous(), image1, H_0to1


def homography_correspondences(
    H_0to1: torch.Tensor, points0: torch.Tensor, height: int, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where ``points0`` land under ``H_0to1``, and which land inside an image of ``height`` x ``width``.

    Points of ``image0`` always have photo content behind them (it is a crop of the photo), so being in view of
    ``image1`` is the only condition.

    Args:
        H_0to1: the homography :math:`(3, 3)` from image0 pixels to image1 pixels.
        points0: points ``(x, y)`` of image0, :math:`(N, 2)`.
        height: the height of image1.
        width: the width of image1.

    Returns:
        ``(points1, valid)``: :math:`(N, 2)` and boolean :math:`(N,)`.
    """
    points1 = transform_points(H_0to1[None], points0[None])[0]
    x, y = points1.unbind(-1)
    valid = torch.isfinite(points1).all(-1) & (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
    return points1, valid


def seeded_generator(*keys: int) -> torch.Generator:
    """A torch generator seeded from integer ``keys``, well mixed so that neighbouring keys give unrelated draws."""
    return torch.Generator().manual_seed(int(np.random.SeedSequence(list(keys)).generate_state(1, np.uint64)[0] >> 1))


class HomographyPairDataset(Dataset):
    """Pairs of views related by a random homography, drawn from a set of photos, as training samples.

    Sample ``index`` uses photo ``index % len(photos)``, and all its randomness (crop, homography, photometric
    change) is fixed by ``(seed, epoch, index)``: a validation set is the same every time, and a training set draws
    new pairs after :meth:`set_epoch` (the training data module's sampler calls it every epoch).

    Photos given as tensors (and the built-in photos) stay in memory; photos given as files are read per sample, so
    a large folder costs no memory.

    Args:
        images: the photos: ``None`` for the built-in training photos, a folder (searched recursively, see
            :func:`list_images`), or a sequence of image tensors :math:`(3, H, W)` in [0, 1] and/or image files.
        crop_size: the side ``S`` of both views.
        loss_stride: the spacing of the anchor grid ``points0`` (:func:`~rdn_kornia.geometry.grid_points`).
        pairs_per_epoch: the number of samples (the dataset's length).
        seed: the seed of all draws.
        photometric: whether each view gets a random photometric change.
        illumination: the probability, per view, that the change is the strong one (see
            :func:`sample_homography_pair`).
        max_angle_deg, scale_range, perspective, max_corner_shift, max_translation: see :func:`random_homography`.

    Each sample is a dict:
        - ``image0``, ``image1``: :math:`(3, S, S)` float32 in [0, 1].
        - ``points0``: :math:`(M, 2)` float32, the anchor grid of image0.
        - ``points1``: :math:`(M, 2)` float32, where the anchors land in image1.
        - ``valid``: :math:`(M,)` bool, the anchor lands inside image1.
        - ``H_0to1``: :math:`(3, 3)` float32, image0 pixels to image1 pixels.

    Example:
        >>> dataset = HomographyPairDataset([torch.rand(3, 100, 120)], crop_size=64, pairs_per_epoch=2)
        >>> sample = dataset[0]
        >>> sample["image1"].shape, sample["points1"].shape, sample["valid"].shape
        (torch.Size([3, 64, 64]), torch.Size([64, 2]), torch.Size([64]))
    """

    def __init__(
        self,
        images: str | Path | Sequence[torch.Tensor | str | Path] | None = None,
        crop_size: int = 256,
        loss_stride: int = 8,
        pairs_per_epoch: int = 1000,
        seed: int = 0,
        photometric: bool = True,
        illumination: float = 0.0,
        max_angle_deg: float = 30.0,
        scale_range: tuple[float, float] = (0.7, 1.4),
        perspective: float = 0.2,
        max_corner_shift: float = 0.05,
        max_translation: float = 0.1,
    ) -> None:
        if images is None:
            images = [image for _, image in builtin_images("train")]
        elif isinstance(images, (str, Path)):
            images = list_images(images)
        if len(images) == 0:
            raise ValueError("images is empty: give at least one image, a folder, or None for the built-in photos")
        for image in images:
            if isinstance(image, torch.Tensor) and (image.ndim != 3 or image.shape[0] != 3):
                raise ValueError(f"image tensors must have shape (3, H, W), got {tuple(image.shape)}")
        if pairs_per_epoch < 1:
            raise ValueError(f"pairs_per_epoch must be >= 1, got {pairs_per_epoch}")
        # Enlarging in-memory photos once here makes the per-sample call a no-op for them.
        self.images = [_cover(image, crop_size) if isinstance(image, torch.Tensor) else Path(image) for image in images]
        self.crop_size = crop_size
        self.pairs_per_epoch = pairs_per_epoch
        self.seed = seed
        self.epoch = 0
        if not 0 <= illumination <= 1:
            raise ValueError(f"illumination must be a probability in [0, 1], got {illumination}")
        self.photometric = photometric
        self.illumination = illumination
        self.homography = {
            "max_angle_deg": max_angle_deg,
            "scale_range": tuple(scale_range),
            "perspective": perspective,
            "max_corner_shift": max_corner_shift,
            "max_translation": max_translation,
        }
        self.points0 = grid_points(crop_size, crop_size, loss_stride)

    def set_epoch(self, epoch: int) -> None:
        """Draw the pairs of ``epoch`` from now on."""
        self.epoch = epoch

    def __len__(self) -> int:
        return self.pairs_per_epoch

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} pairs")
        image = self.images[index % len(self.images)]
        if isinstance(image, Path):
            image = read_image(image)[0]
        generator = seeded_generator(self.seed, self.epoch, index)
        image0, image1, H_0to1 = sample_homography_pair(
            image, self.crop_size, generator, self.photometric, self.illumination, **self.homography
        )
        points1, valid = homography_correspondences(H_0to1, self.points0, self.crop_size, self.crop_size)
        return {
            "image0": image0,
            "image1": image1,
            "points0": self.points0.clone(),
            "points1": points1,
            "valid": valid,
            "H_0to1": H_0to1,
        }


#: the share of a photo folder that validates, in every split of it (data modules, rendered scenes)
VAL_FRACTION = 0.2


def split_evenly(paths: list, val_fraction: float, folder: str) -> tuple[list, list]:
    """Disjoint (train, val) lists: ``val_fraction`` of ``paths``, evenly spaced over the sorted list, validate.

    The split depends only on the file list, not on any seed, so runs with different seeds never validate on an
    image that another run trained on; even spacing spreads validation over the subfolders.
    """
    if len(paths) < 2:
        raise ValueError(
            f"{folder} holds {len(paths)} image: need at least 2 images to split into train and validation"
        )
    count = min(len(paths) - 1, max(1, round(val_fraction * len(paths))))
    val_index = set(np.linspace(0, len(paths) - 1, count).round().astype(int).tolist())
    train = [path for index, path in enumerate(paths) if index not in val_index]
    val = [path for index, path in enumerate(paths) if index in val_index]
    return train, val
