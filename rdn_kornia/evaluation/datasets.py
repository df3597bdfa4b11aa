"""Benchmark readers (HPatches sequences, MegaDepth-1500) and the writer of the built-in HPatches-style benchmark.

All pairs come out in the library's conventions: float RGB images :math:`(1, 3, H, W)` in [0, 1] from
:func:`~rdn_kornia.image.read_image`, pixel-centre coordinates, and ground truth (homographies, intrinsics) expressed
in the pixels of the images as returned, i.e. after any shrinking to ``max_size``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset

from ..data.builtin import BUILTIN_VAL, builtin_images
from ..data.homography import sample_homography_pair, seeded_generator
from ..data.scene_info import read_scene_info
from ..files import atomic_folder
from ..geometry import from_pixel_corner, scaling_homography
from ..image import image_size, read_image

__all__ = [
    "HPATCHES_LARGE_SEQUENCES",
    "HomographyPair",
    "PosePair",
    "HPatchesSequences",
    "MegaDepth1500",
    "save_ppm",
    "write_builtin_benchmark",
]

HPATCHES_LARGE_SEQUENCES: tuple[str, ...] = (
    "i_contruction",
    "i_crownnight",
    "i_dc",
    "i_pencils",
    "i_whitebuilding",
    "v_artisans",
    "v_astronautis",
    "v_talent",
)
"""The 8 high-resolution sequences that D2-Net's protocol leaves out (540 pairs remain)."""

_HPATCHES_VIEWS = range(2, 7)
_BUILTIN_CONF = "builtin_benchmark.json"


@dataclass(frozen=True)
class HomographyPair:
    """Two views related by a homography.

    Attributes:
        name: ``"<sequence>/1_<k>"``.
        sequence: the sequence folder name.
        kind: ``"i"`` (illumination) or ``"v"`` (viewpoint), from the sequence name.
        image0: the reference view :math:`(1, 3, H_0, W_0)`.
        image1: the other view :math:`(1, 3, H_1, W_1)`.
        H_0to1: homography from image-0 to image-1 pixels :math:`(3, 3)`, float64.
    """

    name: str
    sequence: str
    kind: str
    image0: torch.Tensor
    image1: torch.Tensor
    H_0to1: torch.Tensor


@dataclass(frozen=True)
class PosePair:
    """Two calibrated views with known relative pose.

    Attributes:
        name: ``"<scene>/<pair index>"``.
        scene: the scene-info file stem, e.g. ``"0015_0.1_0.3"``.
        image0: first view :math:`(1, 3, H_0, W_0)`.
        image1: second view :math:`(1, 3, H_1, W_1)`.
        K0: intrinsics of ``image0`` in its (resized) pixel-centre coordinates :math:`(3, 3)`, float64.
        K1: intrinsics of ``image1`` :math:`(3, 3)`, float64.
        T_0to1: camera-0 to camera-1 transform, :math:`X_1 = R X_0 + t`, :math:`(4, 4)`, float64.
    """

    name: str
    scene: str
    image0: torch.Tensor
    image1: torch.Tensor
    K0: torch.Tensor
    K1: torch.Tensor
    T_0to1: torch.Tensor


def _read_view(path: Path, max_size: int | None) -> tuple[torch.Tensor, torch.Tensor]:
    """An image :math:`(1, 3, H', W')` read with ``max_size``, and the map :math:`(3, 3)` from file to its pixels."""
    width, height = image_size(path)
    image = read_image(path, max_size)
    scale = torch.tensor([image.shape[-1] / width, image.shape[-2] / height], dtype=torch.float64)
    return image, scaling_homography(scale)


def _read_homography(path: Path) -> torch.Tensor:
    try:
        rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
        matrix = np.array(rows, dtype=np.float64)
    except (OSError, ValueError) as error:  # unreadable, not text, not numbers, or rows of unequal length
        raise ValueError(f"cannot read homography {path}: {error}") from error
    if matrix.shape != (3, 3) or not np.isfinite(matrix).all():
        raise ValueError(f"homography file {path} must hold a finite 3x3 matrix, got shape {matrix.shape}")
    return torch.from_numpy(matrix)


class HPatchesSequences(Dataset):
    """HPatches sequences as pairs ``(1, k)``, ``k = 2..6`` (D2-Net's protocol).

    Layout: ``root/{i_*,v_*}/{1..6}.ppm`` and ``root/<sequence>/H_1_<k>`` (3 x 3 text, image 1 to image k pixels).
    The layout is checked when the dataset is built; images are read on access.

    Args:
        root: the ``hpatches-sequences-release`` folder (or a folder in its layout, like the built-in benchmark).
        max_size: shrink each image whose longer side exceeds this (:func:`~rdn_kornia.image.read_image`; the
            homographies follow); ``None`` keeps the sizes.
        exclude: sequences to leave out; by default the 8 large ones, leaving 540 pairs of the real set.

    Raises:
        FileNotFoundError: ``root`` is missing, has no ``i_*``/``v_*`` sequence, or a sequence lacks an image or an
            ``H_1_k`` file; the message names the path.
    """

    def __init__(
        self, root: str | Path, max_size: int | None = None, exclude: Sequence[str] = HPATCHES_LARGE_SEQUENCES
    ) -> None:
        self.root = Path(root)
        self.max_size = max_size
        if not self.root.is_dir():
            raise FileNotFoundError(f"HPatches root is not a folder: {self.root}")
        self.sequences = sorted(
            path.name
            for path in self.root.iterdir()
            if path.is_dir() and path.name[:2] in ("i_", "v_") and path.name not in set(exclude)
        )
        if not self.sequences:
            raise FileNotFoundError(f"no HPatches sequence folders (i_* or v_*) in {self.root}")
        for sequence in self.sequences:
            for name in [f"{view}.ppm" for view in range(1, 7)] + [f"H_1_{view}" for view in _HPATCHES_VIEWS]:
                if not (self.root / sequence / name).is_file():
                    raise FileNotFoundError(f"HPatches sequence {sequence} lacks {self.root / sequence / name}")

    def __len__(self) -> int:
        return len(self.sequences) * len(_HPATCHES_VIEWS)

    def __getitem__(self, index: int) -> HomographyPair:
        if not 0 <= index < len(self):
            raise IndexError(f"pair index {index} out of range for {len(self)} pairs")
        sequence = self.sequences[index // len(_HPATCHES_VIEWS)]
        view = _HPATCHES_VIEWS[index % len(_HPATCHES_VIEWS)]
        folder = self.root / sequence
        image0, scaling0 = _read_view(folder / "1.ppm", self.max_size)
        image1, scaling1 = _read_view(folder / f"{view}.ppm", self.max_size)
        H = scaling1 @ _read_homography(folder / f"H_1_{view}") @ torch.linalg.inv(scaling0)
        return HomographyPair(f"{sequence}/1_{view}", sequence, sequence[0], image0, image1, H / H[2, 2])

    def __iter__(self) -> Iterator[HomographyPair]:
        return (self[index] for index in range(len(self)))


_SCENE_KEYS = ("image_paths", "intrinsics", "poses", "pair_infos")


def _colmap_to_centre(K: np.ndarray) -> torch.Tensor:
    """COLMAP intrinsics (top-left pixel corner at 0) to kornia's pixel-centre convention."""
    K = torch.as_tensor(np.asarray(K, dtype=np.float64).reshape(3, 3)).clone()
    K[:2, 2] = from_pixel_corner(K[:2, 2])
    return K


class MegaDepth1500(Dataset):
    """MegaDepth-1500, LoFTR's relative-pose test split (1500 pairs of scenes 0015 and 0022).

    Layout (LoFTR's): ``scene_info`` holds one file per scene subset, ``<scene>.npz`` (or a pickled dict), with
    ``image_paths`` (relative to ``root``), ``intrinsics`` (3 x 3 per image, COLMAP convention), ``poses``
    (4 x 4 world-to-camera per image) and ``pair_infos`` (entries ``((i0, i1), overlap, central_matches)``), and
    optionally ``megadepth_test_1500.txt`` listing the files to use (all ``*.npz`` otherwise). Scene-info files are
    read with :func:`~rdn_kornia.data.scene_info.read_scene_info`, which runs no code from them. Images whose longer
    side exceeds ``max_size`` are shrunk to it (:func:`~rdn_kornia.image.read_image`; LoFTR's size rule, without
    its crop to multiples of 8, which only its coarse grid needs) and the intrinsics follow, in pixel-centre
    convention.

    Args:
        root: the MegaDepth test root that the ``image_paths`` are relative to (holding ``Undistorted_SfM``).
        scene_info: the scene-info folder; default ``root/megadepth_test_1500_scene_info``.
        max_size: the largest longer side, 840 or 1600 in LoFTR's papers; ``None`` keeps the sizes.

    Raises:
        FileNotFoundError: a folder, a listed scene-info file or an image is missing; the message names the path.
        ValueError: a scene-info file is unreadable or lacks a key; the message names the file.
    """

    def __init__(self, root: str | Path, scene_info: str | Path | None = None, max_size: int | None = 840) -> None:
        self.root = Path(root)
        self.max_size = max_size
        info_dir = Path(scene_info) if scene_info is not None else self.root / "megadepth_test_1500_scene_info"
        if not self.root.is_dir():
            raise FileNotFoundError(f"MegaDepth root is not a folder: {self.root}")
        if not info_dir.is_dir():
            raise FileNotFoundError(f"MegaDepth-1500 scene-info folder not found: {info_dir}")
        listing = info_dir / "megadepth_test_1500.txt"
        if listing.is_file():
            names = [line.strip() for line in listing.read_text().splitlines() if line.strip()]
            files = [info_dir / (name if name.endswith(".npz") else f"{name}.npz") for name in names]
        else:
            files = sorted(info_dir.glob("*.npz"))
        if not files:
            raise FileNotFoundError(f"no MegaDepth-1500 scene-info files (*.npz) in {info_dir}")
        self.scenes: dict[str, dict] = {}
        self.pairs: list[tuple[str, int]] = []
        for path in files:
            if not path.is_file():
                raise FileNotFoundError(f"MegaDepth-1500 scene-info file listed in {listing} not found: {path}")
            info = read_scene_info(path, _SCENE_KEYS)
            self.scenes[path.stem] = info
            for pair_index, (indices, *_) in enumerate(info["pair_infos"]):
                for image_index in indices:
                    image_path = self.root / str(info["image_paths"][image_index])
                    if not image_path.is_file():
                        raise FileNotFoundError(f"image of pair {pair_index} of {path} not found: {image_path}")
                self.pairs.append((path.stem, pair_index))

    def __len__(self) -> int:
        return len(self.pairs)

    def _view(self, info: dict, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        image, scaling = _read_view(self.root / str(info["image_paths"][index]), self.max_size)
        return image, scaling @ _colmap_to_centre(info["intrinsics"][index])

    def __getitem__(self, index: int) -> PosePair:
        if not 0 <= index < len(self):
            raise IndexError(f"pair index {index} out of range for {len(self)} pairs")
        scene, pair_index = self.pairs[index]
        info = self.scenes[scene]
        (index0, index1), *_ = info["pair_infos"][pair_index]
        image0, K0 = self._view(info, index0)
        image1, K1 = self._view(info, index1)
        pose0 = torch.as_tensor(np.asarray(info["poses"][index0], dtype=np.float64).reshape(4, 4))
        pose1 = torch.as_tensor(np.asarray(info["poses"][index1], dtype=np.float64).reshape(4, 4))
        return PosePair(f"{scene}/{pair_index}", scene, image0, image1, K0, K1, pose1 @ torch.linalg.inv(pose0))

    def __iter__(self) -> Iterator[PosePair]:
        return (self[index] for index in range(len(self)))


_IDENTITY_GEOMETRY = {
    "max_angle_deg": 0.0,
    "scale_range": (1.0, 1.0),
    "perspective": 0.0,
    "max_corner_shift": 0.0,
    "max_translation": 0.0,
}


def save_ppm(image: torch.Tensor, path: Path) -> None:
    """Write an image :math:`(3, H, W)` in [0, 1] as 8-bit PPM (HPatches' format)."""
    array = (image.clamp(0.0, 1.0) * 255.0).round().to(torch.uint8).permute(1, 2, 0).numpy()
    Image.fromarray(np.ascontiguousarray(array)).save(path)


def _write_sequence(folder: Path, photo: torch.Tensor, crop_size: int, generator: torch.Generator, kind: str) -> None:
    """One HPatches-style sequence: a clean crop as ``1.ppm`` and five changed views of it with their ``H_1_k``."""
    reference, _, _ = sample_homography_pair(photo, crop_size, generator, photometric=False)
    folder.mkdir()
    save_ppm(reference, folder / "1.ppm")
    geometry = _IDENTITY_GEOMETRY if kind == "i" else {}
    for view in _HPATCHES_VIEWS:
        # the reference is exactly crop_size, so the crop is the reference itself and only the view changes
        _, image, H = sample_homography_pair(reference, crop_size, generator, photometric=True, **geometry)
        save_ppm(image, folder / f"{view}.ppm")
        np.savetxt(folder / f"H_1_{view}", (H / H[2, 2]).double().numpy(), fmt="%.17g")


def write_builtin_benchmark(
    root: str | Path,
    seed: int = 0,
    crop_size: int = 256,
    sequences_per_image: int = 2,
    names: Sequence[str] = BUILTIN_VAL,
) -> Path:
    """Write the built-in benchmark: held-back random views of the built-in validation photos, in HPatches layout.

    For each photo in ``names`` and ``j < sequences_per_image`` it writes two sequences, ``i_builtin_<name>_<j>``
    (photometric change only, identity homographies: HPatches' illumination split) and ``v_builtin_<name>_<j>``
    (random homography and photometric change: the viewpoint split). Each holds a clean ``crop_size`` crop of the
    photo as ``1.ppm``, five changed views ``2.ppm`` ... ``6.ppm`` and their ``H_1_k`` files; views come from
    :func:`~rdn_kornia.data.homography.sample_homography_pair`, the generator of the training pairs, with a fixed
    seed, on photos that training never sees. :class:`HPatchesSequences` reads the result.

    The configuration is stored in ``root/builtin_benchmark.json``. Calling again with the same configuration leaves
    the files alone; the folder is written in a temporary sibling and moved into place, so it is never half written.

    Args:
        root: the benchmark folder; it must not exist, be empty, or hold this same benchmark.
        seed: the seed of all draws.
        crop_size: side of every image.
        sequences_per_image: sequences of each split per photo.
        names: validation photos to use (a subset of :data:`~rdn_kornia.data.builtin.BUILTIN_VAL`).

    Returns:
        ``root``.

    Raises:
        FileExistsError: ``root`` holds something else (another configuration, or files that are not a benchmark).
        ValueError: a name is not a validation photo.
    """
    root = Path(root)
    unknown = sorted(set(names) - set(BUILTIN_VAL))
    if unknown:
        raise ValueError(f"{unknown} are not built-in validation photos; choose from {BUILTIN_VAL}")
    conf = {"seed": seed, "crop_size": crop_size, "sequences_per_image": sequences_per_image, "names": list(names)}
    if root.exists() and any(root.iterdir()):
        conf_path = root / _BUILTIN_CONF
        if not conf_path.is_file():
            raise FileExistsError(f"{root} is not empty and holds no {_BUILTIN_CONF}; refusing to write into it")
        existing = json.loads(conf_path.read_text())
        if existing != conf:
            raise FileExistsError(f"{root} holds a built-in benchmark of another configuration {existing}, not {conf}")
        return root
    photos = dict(builtin_images("val"))
    with atomic_folder(root) as staging:
        for name in names:
            for j in range(sequences_per_image):
                for kind_index, kind in enumerate(("i", "v")):
                    # keyed by the photo, not its place in names: a photo's sequences are the same in any subset
                    generator = seeded_generator(seed, BUILTIN_VAL.index(name), j, kind_index)
                    _write_sequence(staging / f"{kind}_builtin_{name}_{j}", photos[name], crop_size, generator, kind)
        (staging / _BUILTIN_CONF).write_text(json.dumps(conf, indent=2) + "\n")
    return root
