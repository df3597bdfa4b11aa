"""A piecewise-planar scene with known cameras: three textured rectangles at different depths (scikit-image photos),
seen by pinhole cameras on an arc, rendered by casting each pixel's ray onto the planes (what each plane's induced
homography does) and keeping the nearest hit, so the front planes occlude the back one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from skimage import data

#: (photo, corner, first side, second side) of each rectangle, in world units; the camera arc looks along +z
PLANES = (
    (data.astronaut, (-9.0, -7.0, 11.0), (18.0, 0.0, 0.0), (0.0, 14.0, 0.0)),  # the back wall, behind every view
    (data.coffee, (-3.6, -2.2, 7.2), (3.2, 0.0, 1.6), (0.0, 2.4, 0.0)),  # tilted about the vertical axis
    (data.chelsea, (0.6, -0.6, 5.5), (2.4, 0.0, -0.4), (0.0, 1.6, 0.4)),  # tilted both ways, the nearest
)
TARGET = np.array([0.0, 0.0, 8.0])  # every camera looks at this point
SUPERSAMPLING = 2  # rays per pixel side, averaged: the textures are finer than the pixels in places


def look_at(centre: np.ndarray, target: np.ndarray = TARGET) -> np.ndarray:
    """The world-to-camera rotation (3, 3) of a camera at ``centre`` looking at ``target``, image y down."""
    forward = (target - centre) / np.linalg.norm(target - centre)
    right = np.cross([0.0, 1.0, 0.0], forward)
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(forward, right), forward])


def camera_centres(count: int) -> np.ndarray:
    """``count`` camera centres (count, 3) on an arc around :data:`TARGET`, some up and down (not collinear)."""
    angles = np.radians(np.linspace(-16.0, 16.0, count))
    heights = 0.5 * np.sin(np.linspace(0.0, 2.0 * np.pi, count, endpoint=False))
    return np.stack([8.0 * np.sin(angles), heights, 8.0 - 8.0 * np.cos(angles)], axis=1)


def render(centre: np.ndarray, width: int, height: int, focal: float) -> np.ndarray:
    """The view (H, W, 3) uint8 of a camera at ``centre`` looking at :data:`TARGET` (principal point centred)."""
    rotation = look_at(centre)
    side = SUPERSAMPLING
    xs = (np.arange(width * side) + 0.5) / side - 0.5  # pixel centres of the fine grid, in coarse pixels
    ys = (np.arange(height * side) + 0.5) / side - 0.5
    gx, gy = np.meshgrid(xs, ys)
    rays = np.stack([(gx - (width - 1) / 2) / focal, (gy - (height - 1) / 2) / focal, np.ones_like(gx)], -1)
    rays = rays @ rotation  # camera to world: R^T d, row vectors
    depth = np.full(gx.shape, np.inf)
    colour = np.zeros((*gx.shape, 3))
    for photo, corner, first, second in PLANES:
        corner, first, second = map(np.asarray, (corner, first, second))
        normal = np.cross(first, second)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (normal @ (corner - centre)) / (rays @ normal)
        hit = centre + t[..., None] * rays - corner
        a, b = hit @ first / (first @ first), hit @ second / (second @ second)
        inside = (t > 0) & (t < depth) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
        texture = torch.from_numpy(np.ascontiguousarray(photo())).permute(2, 0, 1)[None].float()
        where = torch.from_numpy(np.stack([a[inside], b[inside]], -1) * 2 - 1).float()[None, None]
        sampled = F.grid_sample(texture, where, mode="bilinear", align_corners=False)[0, :, 0].T.numpy()
        colour[inside], depth[inside] = sampled, t[inside]
    if not np.isfinite(depth).all():
        raise ValueError(f"the back wall does not fill the view of the camera at {centre.tolist()}")
    colour = colour.reshape(height, side, width, side, 3).mean((1, 3))
    return np.clip(colour.round(), 0, 255).astype(np.uint8)


def write_scene(folder: Path, count: int = 5, width: int = 320, height: int = 240) -> np.ndarray:
    """``view0.png`` ... in ``folder`` (created); the true camera centres (count, 3), in the files' order."""
    folder.mkdir(parents=True, exist_ok=True)
    centres = camera_centres(count)
    for index, centre in enumerate(centres):
        Image.fromarray(render(centre, width, height, focal=0.9 * width)).save(folder / f"view{index}.png")
    return centres
