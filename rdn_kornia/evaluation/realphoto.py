"""The real-photo benchmark: HPatches-style sequences of the corpus's test photographs, fixed by a seed and versioned.

Each test photograph of a built corpus (:func:`~rdn_kornia.data.corpus.build_corpus`) gives ``v_<id>_<j>``
sequences (the reference view and five views under homographies of growing strength, up to strong perspective,
±45° rotation and scale 0.5–2) and ``i_<id>_<j>`` sequences (identity geometry; exposure, gamma and colour casts
with noise, blur, JPEG or night-like darkening). The reference ``1.ppm`` is the central two thirds of the photo,
so that views which zoom out or turn still show the photo around it. :class:`~rdn_kornia.evaluation.HPatchesSequences`
reads the result.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch
from kornia.geometry import transform_points, warp_perspective

from ..data.corpus import read_manifest
from ..data.homography import random_homography, seeded_generator
from ..data.illumination import ILLUMINATION_EFFECTS, illumination_change
from ..files import atomic_folder
from ..image import read_image, resize_max_side
from .datasets import save_ppm

__all__ = ["REALPHOTO_VERSION", "write_realphoto_benchmark"]

REALPHOTO_VERSION = 1
"""The version of the sequence generator; a change to what it writes raises it."""

_CONF = "benchmark.json"
_VIEWS = range(2, 7)
_CONTEXT = 1.5  # the photo's side over the reference's side
_MIN_OVERLAP = 0.15  # both views must show at least this share of the other
_MIN_COVER = 0.6  # and one of them this share
_ATTEMPTS = 200


def _overlap(H: torch.Tensor, height: int, width: int) -> tuple[float, float]:
    """The share of the reference that lands in the view under ``H`` :math:`(3, 3)`, and of the view seen in it."""
    ys, xs = torch.meshgrid(torch.linspace(0, height - 1, 24), torch.linspace(0, width - 1, 32), indexing="ij")
    grid = torch.stack([xs, ys], -1).reshape(-1, 2).double()

    def inside(points: torch.Tensor) -> float:
        x, y = points.unbind(-1)
        return float(((x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)).double().mean())

    forward = transform_points(H[None].double(), grid[None])[0]
    backward = transform_points(torch.linalg.inv(H.double())[None], grid[None])[0]
    return inside(forward), inside(backward)


def _viewpoint(height: int, width: int, strength: float, generator: torch.Generator) -> torch.Tensor:
    """A homography :math:`(3, 3)` of growing ``strength`` in (0, 1] whose views overlap enough; float64."""
    for _ in range(_ATTEMPTS):
        H = random_homography(
            height,
            width,
            generator,
            max_angle_deg=45.0 * strength,
            scale_range=(2.0**-strength, 2.0**strength),
            perspective=0.5 * strength,
            max_corner_shift=0.05 * strength,
            max_translation=0.15 * strength,
        ).double()
        shown, seen = _overlap(H, height, width)
        if min(shown, seen) >= _MIN_OVERLAP and max(shown, seen) >= _MIN_COVER:
            return H / H[2, 2]
    raise RuntimeError(f"no homography of strength {strength} kept enough overlap in {_ATTEMPTS} draws")


def _write_sequence(folder: Path, photo: torch.Tensor, generator: torch.Generator, kind: str) -> None:
    """One sequence: the central crop of ``photo`` :math:`(3, H, W)` as ``1.ppm``, five views and their ``H_1_k``."""
    _, height, width = photo.shape
    crop_height, crop_width = round(height / _CONTEXT), round(width / _CONTEXT)
    top, left = (height - crop_height) // 2, (width - crop_width) // 2
    reference = photo[:, top : top + crop_height, left : left + crop_width]
    to_reference = torch.tensor([[1.0, 0.0, -left], [0.0, 1.0, -top], [0.0, 0.0, 1.0]], dtype=torch.float64)
    folder.mkdir()
    save_ppm(reference, folder / "1.ppm")
    offset = int(torch.randint(len(ILLUMINATION_EFFECTS), (), generator=generator))
    for view in _VIEWS:
        if kind == "v":
            H = _viewpoint(crop_height, crop_width, (view - 1) / len(_VIEWS), generator)
            # view(H p) = reference(p) = photo(p + offset): warp the whole photo so the views show its surroundings
            image = warp_perspective(
                photo[None], (H @ to_reference).float()[None], (crop_height, crop_width), align_corners=True
            )[0]
        else:
            H = torch.eye(3, dtype=torch.float64)
            effect = ILLUMINATION_EFFECTS[(view - 2 + offset) % len(ILLUMINATION_EFFECTS)]
            image = illumination_change(reference, effect, generator)
        save_ppm(image, folder / f"{view}.ppm")
        np.savetxt(folder / f"H_1_{view}", H.numpy(), fmt="%.17g")


def _photo_key(photo_id: str) -> int:
    """A stable integer of a photo id, so a photo's sequences do not depend on which others are written."""
    return int.from_bytes(hashlib.sha256(photo_id.encode()).digest()[:7], "big")


def write_realphoto_benchmark(
    corpus_dir: str | Path,
    root: str | Path,
    *,
    seed: int = 0,
    version: int = REALPHOTO_VERSION,
    long_side: int = 640,
    sequences_per_photo: int = 2,
) -> Path:
    """Write the real-photo benchmark of the corpus's test photographs into ``root`` (HPatches layout).

    For each test photo and ``j < sequences_per_photo`` it writes ``v_<id>_<j>`` and ``i_<id>_<j>``, each with
    ``1.ppm`` ... ``6.ppm`` and ``H_1_2`` ... ``H_1_6`` (reference pixels to view pixels, kornia's pixel-centre
    convention). Views ``2`` to ``6`` of a v-sequence grow in strength, the last reaching ±45° rotation, scale 0.5 or
    2 and strong perspective, always overlapping the reference; each i-sequence shows every effect (none, noise,
    blur, JPEG, night) once. The reference's longer side is ``long_side``.

    ``root/benchmark.json`` records the version, seed, sizes, photos with their sha256s and the sha256 of every
    written file. Calling again with the same configuration leaves the files alone; the folder is written in a
    temporary sibling and moved into place.

    Args:
        corpus_dir: a built corpus (holding ``manifest.json``).
        root: the benchmark folder; it must not exist, be empty, or hold this same benchmark.
        seed: the seed of all draws.
        version: the generator version to write; only :data:`REALPHOTO_VERSION` is supported.
        long_side: the reference's longer side in pixels (at least 640).
        sequences_per_photo: sequences of each kind per photo.

    Returns:
        ``root``.

    Raises:
        FileNotFoundError: ``corpus_dir`` has no manifest, or a test photo's file is missing.
        FileExistsError: ``root`` holds another benchmark, or files that are not a benchmark.
        ValueError: an unsupported version, ``long_side < 640``, no test photos, or a photo too small.
    """
    if version != REALPHOTO_VERSION:
        raise ValueError(f"version={version} is not supported: this code writes version {REALPHOTO_VERSION}")
    if long_side < 640:
        raise ValueError(f"long_side must be at least 640, got {long_side}")
    if sequences_per_photo < 1:
        raise ValueError(f"sequences_per_photo must be >= 1, got {sequences_per_photo}")
    corpus_dir, root = Path(corpus_dir), Path(root)
    photos = [entry for entry in read_manifest(corpus_dir)["images"] if entry["split"] == "test"]
    if not photos:
        raise ValueError(f"the corpus in {corpus_dir} has no test photos")
    conf = {
        "version": version,
        "seed": seed,
        "long_side": long_side,
        "sequences_per_photo": sequences_per_photo,
        "photos": [{"id": entry["id"], "sha256": entry["image_sha256"]} for entry in photos],
    }
    if root.exists() and any(root.iterdir()):
        conf_path = root / _CONF
        if not conf_path.is_file():
            raise FileExistsError(f"{root} is not empty and holds no {_CONF}; refusing to write into it")
        existing = {key: value for key, value in json.loads(conf_path.read_text()).items() if key != "files"}
        if existing != conf:
            raise FileExistsError(f"{root} holds a real-photo benchmark of another configuration, not {conf}")
        return root
    with atomic_folder(root) as staging:
        for entry in photos:
            photo = _load_photo(corpus_dir / entry["path"], long_side)
            for j in range(sequences_per_photo):
                for kind_index, kind in enumerate(("i", "v")):
                    generator = seeded_generator(seed, _photo_key(entry["id"]), j, kind_index)
                    _write_sequence(staging / f"{kind}_{entry['id']}_{j}", photo, generator, kind)
        files = {
            path.relative_to(staging).as_posix(): hashlib.sha256(path.read_bytes()).hexdigest()
            for path in sorted(staging.rglob("*"))
            if path.is_file()
        }
        (staging / _CONF).write_text(json.dumps({**conf, "files": files}, indent=1) + "\n")
    return root


def _load_photo(path: Path, long_side: int) -> torch.Tensor:
    """The photo :math:`(3, H, W)` at the size where its central crop has ``long_side`` on the longer side."""
    photo = read_image(path)
    needed = round(long_side * _CONTEXT)
    if max(photo.shape[-2:]) < needed:
        raise ValueError(f"test photo {path} is {tuple(photo.shape[-2:])}, smaller than {needed} on the longer side")
    return resize_max_side(photo, needed)[0][0]
