"""Images: reading files as float RGB batches, their size on disk, and shrinking with one interpolation.

Every image of the library enters through :func:`read_image` as :math:`(1, 3, H, W)` float32 in [0, 1], and every
size limit means the same thing: the longer side is shrunk to at most ``max_size`` pixels with hloc's rule
``round(side * max_size / long_side)`` by area interpolation, and never enlarged.

Pixel values are scaled by the range of the file's own type: 8-bit modes by 255, unsigned 16-bit grey (PIL modes
``I;16*``) by 65535, signed 16-bit TIFFs by 32767, 32-bit integers (mode ``I``) by :math:`2^{31} - 1`, and 32-bit
float (mode ``F``) not at all: it must already be in [0, 1]. Negative values are refused, never clipped. Alpha is
dropped, palette and CMYK images become RGB, 16-bit RGB (which PIL opens as 8-bit RGB) stays as PIL gives it.

Large files: PIL refuses images above twice ``PIL.Image.MAX_IMAGE_PIXELS`` as possible decompression bombs, and
so does this module, with a :class:`ValueError`; that limit is PIL's own setting, raised there for trusted files.
Below it, ``max_size`` keeps memory bounded: JPEGs are decoded at a reduced scale (PIL's ``draft``) and other
formats are box-reduced by an integer factor (PIL's ``reduce``) before the pixels become floats, so no full-size
float array is ever built. The result equals reading the full image and calling :func:`resize_max_side` except
where that shortcut is taken, i.e. where the long side is at least twice ``max_size``: there PIL's box average is
rounded to the file's bit depth (and JPEG's reduced-scale decoding is its own filter), a difference of about one
grey level. Read files with ``read_image(path, max_size)`` (as the evaluation datasets do) so that one ``max_size``
gives the network the same pixels everywhere; :func:`resize_max_side` is for images already in memory.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

__all__ = ["list_images", "IMAGE_SUFFIXES", "image_size", "max_side_size", "read_image", "resize_max_side", "to_tensor"]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")

_DECODE_ERRORS = (OSError, SyntaxError, ValueError, EOFError, struct.error)  # what PIL raises on bad data
_FLOAT_TOLERANCE = 1e-3  # float images may overshoot [0, 1] by rounding; beyond this they are in another range
_TIFF_BITS_PER_SAMPLE, _TIFF_SAMPLE_FORMAT = 258, 339


def max_side_size(height: int, width: int, max_size: int | None) -> tuple[int, int]:
    """``(H', W')`` after shrinking the longer side to at most ``max_size`` with hloc's rule; never larger."""
    if max_size is not None and max_size < 1:
        raise ValueError(f"max_size must be >= 1 or None, got {max_size}")
    long_side = max(height, width)
    if max_size is None or long_side <= max_size:
        return height, width
    factor = max_size / long_side
    return max(1, round(height * factor)), max(1, round(width * factor))


def resize_max_side(image: torch.Tensor, max_size: int | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Shrink images so that the longer side is at most ``max_size`` (hloc's size rule, area interpolation).

    Args:
        image: :math:`(B, C, H, W)`.
        max_size: the largest side; ``None``, or a side already short enough, returns ``image`` itself.

    Returns:
        The images :math:`(B, C, H', W')` and the scale ``(W' / W, H' / H)`` it applied, float32 :math:`(2,)`.
        :func:`~rdn_kornia.geometry.scaling_homography` turns that scale into the pixel map of the resize.

    Example:
        >>> resized, scale = resize_max_side(torch.rand(1, 3, 480, 640), 320)
        >>> resized.shape, scale.tolist()
        (torch.Size([1, 3, 240, 320]), [0.5, 0.5])
    """
    if image.ndim != 4:
        raise ValueError(f"image must be (B, C, H, W), got shape {tuple(image.shape)}")
    height, width = image.shape[-2:]
    size = max_side_size(height, width, max_size)
    if size != (height, width):
        image = F.interpolate(image, size=size, mode="area")
    return image, torch.tensor([size[1] / width, size[0] / height])


def to_tensor(array: np.ndarray) -> torch.Tensor:
    """An ``uint8`` or float array :math:`(H, W)`, :math:`(H, W, 3)` or :math:`(H, W, 4)` as :math:`(1, 3, H, W)`.

    ``uint8`` is divided by 255; float arrays are taken as [0, 1] and clamped; grey is repeated to RGB and a fourth
    (alpha) channel dropped. The result is a view of an :math:`(H, W, 3)` array (channels-last strides), as decoders
    give it.
    """
    if array.ndim == 2:
        array = np.repeat(array[..., None], 3, axis=-1)
    if array.ndim != 3 or array.shape[-1] not in (3, 4):
        raise ValueError(f"expected an image array of shape (H, W), (H, W, 3) or (H, W, 4), got {array.shape}")
    array = array[..., :3]
    tensor = torch.from_numpy(np.array(array, copy=True)).permute(2, 0, 1)[None]  # a copy: decoded arrays are read-only
    if array.dtype == np.uint8:
        return tensor.float() / 255.0
    return tensor.float().clamp(0.0, 1.0)


def _open(path: Path) -> Image.Image:
    _check_file(path)
    try:
        return Image.open(path)
    except Image.DecompressionBombError as error:
        raise _too_large(path, error) from error
    except _DECODE_ERRORS as error:
        raise ValueError(f"cannot read image {path}: {error}") from error


def _check_file(path: Path) -> None:
    """Refuse a ``path`` that is not a regular file before opening it (reading a FIFO would wait for a writer)."""
    if path.is_file():
        return
    if path.is_dir():
        raise IsADirectoryError(f"image {path} is a folder, not an image file")
    if path.exists():
        raise OSError(f"image {path} is not a regular file (a FIFO, socket or device): give an image file")
    raise FileNotFoundError(f"image file not found: {path}")


def _too_large(path: Path, error: Exception) -> ValueError:
    return ValueError(
        f"image {path} is too large to decode safely ({error}); if the file is trusted, raise "
        "PIL.Image.MAX_IMAGE_PIXELS, and read it with max_size so that memory stays bounded"
    )


def image_size(path: str | Path) -> tuple[int, int]:
    """``(W, H)`` of an image file, read from its header only.

    Raises:
        FileNotFoundError: the file does not exist.
        IsADirectoryError: ``path`` is a folder.
        OSError: ``path`` is not a regular file (a FIFO, socket or device).
        ValueError: the file is not an image PIL can read, or is over PIL's decompression-bomb limit.
    """
    path = Path(path)
    with _open(path) as image:
        return image.size


def _canonical(image: Image.Image) -> tuple[Image.Image, float]:
    """``image`` in a mode that PIL can reduce (``L``, ``RGB``, ``I`` or ``F``) and the value of white in it."""
    mode = image.mode
    if mode in ("L", "RGB"):
        return image, 255.0
    if mode in ("1", "LA", "La"):
        return image.convert("L"), 255.0
    if mode.startswith("I;16"):
        return image.convert("I"), 65535.0
    if mode == "I":
        return image, _integer_white(image)
    if mode == "F":
        return image, 1.0
    return image.convert("RGB"), 255.0


def _integer_white(image: Image.Image) -> float:
    """The largest value of the type behind a 32-bit integer (``I``) image: PIL also widens 16-bit types to it."""
    if image.format == "TIFF":
        bits = int(np.max(image.tag_v2.get(_TIFF_BITS_PER_SAMPLE, 32)))
        signed = int(np.max(image.tag_v2.get(_TIFF_SAMPLE_FORMAT, 1))) == 2
        return float(2 ** (bits - signed) - 1)
    if image.format == "PNG":  # older PIL versions open 16-bit grey PNGs as "I"
        return 65535.0
    return float(2**31 - 1)


def _decode(image: Image.Image, max_size: int | None) -> tuple[Image.Image, float, tuple[int, int]]:
    """Decode ``image``, shrunk while decoding where ``max_size`` allows it; also the final ``(H', W')``."""
    width, height = image.size
    size = max_side_size(height, width, max_size)
    if image.format == "JPEG" and min(width // size[1], height // size[0]) >= 2:
        image.draft(None, (size[1], size[0]))  # DCT scaling by 1/2, 1/4 or 1/8, never below the requested size
    image, white = _canonical(image)
    factor = min(image.width // size[1], image.height // size[0])
    if factor >= 2:
        image = image.reduce(factor)  # box average: at least the requested size, at integer-factor cost
    return image, white, size


def read_image(path: str | Path, max_size: int | None = None) -> torch.Tensor:
    """Read an image file as a float RGB batch :math:`(1, 3, H, W)` in [0, 1]; grey is repeated to RGB.

    Args:
        path: the image file.
        max_size: shrink the longer side to at most this many pixels (hloc's rule, area interpolation), while
            decoding where possible, see the module's notes; ``None`` keeps the file's size.

    Raises:
        FileNotFoundError: the file does not exist.
        IsADirectoryError: ``path`` is a folder.
        OSError: ``path`` is not a regular file (a FIFO, socket or device).
        ValueError: the file is not a readable image, is over PIL's decompression-bomb limit, or is a float image
            with values outside [0, 1] (or a signed one with negative values); the message names the file.
    """
    path = Path(path)
    with _open(path) as image:
        try:
            decoded, white, size = _decode(image, max_size)
            array = np.asarray(decoded)
        except Image.DecompressionBombError as error:
            raise _too_large(path, error) from error
        except _DECODE_ERRORS as error:
            raise ValueError(f"cannot read image {path}: {error}") from error
    tensor = to_tensor(array if array.dtype == np.uint8 else _high_depth(array, white, path))
    if tuple(tensor.shape[-2:]) != size:
        tensor = F.interpolate(tensor, size=size, mode="area")
    return tensor


def _high_depth(array: np.ndarray, white: float, path: Path) -> np.ndarray:
    """A grey 32-bit integer or float array :math:`(H, W)` divided by ``white``: float32 in [0, 1]."""
    low, high = (float(array.min()), float(array.max())) if array.size else (0.0, 0.0)
    tolerance = _FLOAT_TOLERANCE if array.dtype.kind == "f" else 0.0
    if not (np.isfinite(low) and np.isfinite(high) and low >= -tolerance and high <= white * (1 + tolerance)):
        raise ValueError(
            f"image {path} holds values in [{low:g}, {high:g}], outside [0, {white:g}] of its type {array.dtype}"
        )
    return (array.astype(np.float64) / white).astype(np.float32)


def list_images(folder: str | Path) -> list[Path]:
    """All image files under ``folder``, recursively, sorted (suffixes :data:`IMAGE_SUFFIXES`).

    Raises:
        FileNotFoundError: ``folder`` does not exist.
        NotADirectoryError: ``folder`` is not a folder.
        ValueError: ``folder`` holds no image.
    """
    folder = Path(folder)
    if not folder.exists():
        raise FileNotFoundError(f"image folder not found: {folder}")
    if not folder.is_dir():
        raise NotADirectoryError(f"not a folder: {folder}")
    paths = sorted(path for path in folder.rglob("*") if path.suffix.lower() in IMAGE_SUFFIXES and path.is_file())
    if not paths:
        raise ValueError(f"no images ({', '.join(IMAGE_SUFFIXES)}) found under {folder}")
    return paths
