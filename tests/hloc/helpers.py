"""What the hloc tests share: image crops on disk, a seeded untrained feature, extraction and reading h5 contents."""

from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from PIL import Image

from rdn_kornia import RDNFeature
from rdn_kornia.hloc import extract_features, list_h5_names

QUIET = {"accelerator": "cpu", "progress": False}


def save(photo: torch.Tensor, path: Path, x: int, y: int, width: int, height: int) -> None:
    """Write the crop ``photo[..., y:y+height, x:x+width]`` of a (1, 3, H, W) photo to ``path`` (format from suffix)."""
    crop = photo[0, :, y : y + height, x : x + width]
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((crop.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(path)


def image_folder(root: Path, photo: torch.Tensor) -> Path:
    """A PNG, a PPM in a subfolder (names with '/') and a file that is not an image."""
    save(photo, root / "a.png", 200, 180, 128, 96)
    save(photo, root / "sub" / "b.ppm", 120, 60, 96, 64)
    (root / "notes.txt").write_text("not an image")
    return root


def make_feature(stride: int = 8) -> RDNFeature:
    """An untrained RDN(mchan=1), the same weights at every call."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return RDNFeature(stride=stride, mchan=1).eval()


def extract(images: Path, output: Path, feature: RDNFeature | None = None, **kwargs: Any) -> Path:
    return extract_features(images, output, feature or make_feature(), **{"max_size": None, **QUIET, **kwargs})


def read(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """The datasets of an h5 file by group name."""
    with h5py.File(path, "r") as file:
        return {name: {key: value[()] for key, value in file[name].items()} for name in list_h5_names(file)}


def contents(path: Path) -> dict[str, Any]:
    """Everything hloc or a resumed run reads: root attributes, and every dataset's dtype, bytes and attributes."""
    with h5py.File(path, "r") as file:
        items: dict[str, Any] = {"/": dict(file.attrs.items())}

        def visit(name: str, item: h5py.HLObject) -> None:
            attrs = {key: np.asarray(value).tolist() for key, value in item.attrs.items()}
            if isinstance(item, h5py.Dataset):
                items[name] = (item.dtype.str, item.shape, item[()].tobytes(), attrs)
            else:
                items[name] = attrs

        file.visititems(visit)
    return items
