"""Rendered training scenes with parallax: piecewise-planar rooms, boxes, stairs and street facades, textured
with photographs, seen from cameras that move strongly, written in D2-Net's MegaDepth layout.

Homography pairs have no depth edges, occlusions or parallax; these scenes have all three, with exact depth.
Rendering is pyrender's (OpenGL through OSMesa, no display or GPU needed; the ``render`` extra, see
:func:`open_renderer`). Every scene is drawn from ``(seed, split, scene index)`` alone, so a build is reproducible
(with the same OSMesa); a killed one leaves nothing and is rerun whole.

Conventions: world ``z`` is up, in metres. Poses are world-to-camera in OpenCV's frame (``x`` right, ``y`` down,
``z`` forward); intrinsics follow COLMAP (top-left pixel *corner* at ``(0, 0)``), as the MegaDepth reader expects:
pyrender's ``IntrinsicsCamera`` puts the principal point in the same corner convention, so ``K`` goes to it as
it is. Depth is the ``z`` of the camera frame, 0 where a ray hits nothing (the sky of a street).

Output (read by :class:`~rdn_kornia.data.megadepth.MegaDepthPairDataset` and ``conf/rdn_parallax.yaml``)::

    <root>/scene_info/<scene>.npz                       image_paths, depth_paths, intrinsics, poses,
                                                        overlap_matrix, scale_ratio_matrix
    <root>/Undistorted_SfM/<scene>/images/<view>.jpg
    <root>/phoenix/S6/zl548/MegaDepth_v1/<scene>/dense0/depths/<view>.h5
    <root>/train_scenes.txt, <root>/valid_scenes.txt    scenes textured with training / validation photos
    <root>/parallax.json                                the build's settings
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from PIL import Image

from ..files import atomic_folder
from ..geometry import grid_points
from .megadepth import depth_correspondences, interpolate_depth
from .scene_info import object_array

__all__ = [
    "PlanarScene",
    "camera_sampler",
    "look_at",
    "open_renderer",
    "random_scene",
    "render_parallax_dataset",
    "view_overlap",
]

_TEXTURE_SIDE = 1024  # photos are resized to at most this side before they become textures
_JPEG_QUALITY = 95
_MIN_DEPTH = 0.3  # a view whose nearest surface is closer than this (metres) is redrawn
_MIN_COVERAGE = 0.5  # ... and one whose pixels see a surface less often than this
_OVERLAP_STRIDE = 16
_MAX_TRIES = 20  # cameras drawn per view asked for before a scene is given up


@dataclass
class PlanarScene:
    """Textured quads: ``corners`` :math:`(Q, 4, 3)` (world, in order around the quad), ``uv`` :math:`(Q, 4, 2)`
    texture coordinates in [0, 1], ``photo`` :math:`(Q,)` the index of each quad's
    photo."""

    corners: np.ndarray
    uv: np.ndarray
    photo: np.ndarray


class _Builder:
    """Collects textured quads: each tile a crop of a random photo at a random texel density (photos are drawn
    with replacement, so a scene may show one photo on several tiles, with other crops)."""

    def __init__(self, rng: np.random.Generator, photo_sizes: Sequence[tuple[int, int]]) -> None:
        self.rng = rng
        self.photo_sizes = photo_sizes
        self.corners: list[np.ndarray] = []
        self.uv: list[np.ndarray] = []
        self.photo: list[int] = []

    def quad(self, origin: np.ndarray, across: np.ndarray, up: np.ndarray) -> None:
        """The quad ``origin``, ``origin + across``, ``origin + across + up``, ``origin + up``, cut into tiles of
        at most 2.5-6 m a side, each a crop that its photo holds whole (a tile never repeats a texture)."""
        origin, across, up = (np.asarray(v, np.float64) for v in (origin, across, up))
        tile = self.rng.uniform(2.5, 6.0)
        columns = max(1, math.ceil(np.linalg.norm(across) / tile))
        rows = max(1, math.ceil(np.linalg.norm(up) / tile))
        step_across, step_up = across / columns, up / rows
        for column in range(columns):
            for row in range(rows):
                self._tile(origin + column * step_across + row * step_up, step_across, step_up)

    def _tile(self, origin: np.ndarray, across: np.ndarray, up: np.ndarray) -> None:
        photo = int(self.rng.integers(len(self.photo_sizes)))
        height, width = self.photo_sizes[photo]
        length_across, length_up = np.linalg.norm(across), np.linalg.norm(up)
        pixels_per_metre = min(self.rng.uniform(100.0, 400.0), width / length_across, height / length_up)
        u, v = length_across * pixels_per_metre / width, length_up * pixels_per_metre / height
        u0, v0 = self.rng.uniform(0.0, max(1.0 - u, 0.0)), self.rng.uniform(0.0, max(1.0 - v, 0.0))
        self.corners.append(np.stack([origin, origin + across, origin + across + up, origin + up]))
        self.uv.append(np.array([[u0, v0], [u0 + u, v0], [u0 + u, v0 + v], [u0, v0 + v]]))
        self.photo.append(photo)

    def box(self, centre: np.ndarray, size: np.ndarray, yaw: float, bottom: bool = False) -> None:
        """A cuboid standing at ``centre`` (the middle of its bottom face), ``size`` (x, y, z), turned by ``yaw``."""
        c, s = math.cos(yaw), math.sin(yaw)
        ex = np.array([c, s, 0.0]) * size[0]
        ey = np.array([-s, c, 0.0]) * size[1]
        ez = np.array([0.0, 0.0, size[2]])
        low = np.asarray(centre, np.float64) - ex / 2 - ey / 2
        self.quad(low, ex, ez)
        self.quad(low + ex, ey, ez)
        self.quad(low + ex + ey, -ex, ez)
        self.quad(low + ey, -ey, ez)
        self.quad(low + ez, ex, ey)
        if bottom:
            self.quad(low, ey, ex)

    def stairs(self, start: np.ndarray, yaw: float, steps: int, rise: float, run: float, width: float) -> np.ndarray:
        """``steps`` steps climbing along ``yaw`` from ``start`` (the middle of the first step's front edge);
        returns the middle of the flight's slope."""
        direction = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        for step in range(steps):
            centre = np.asarray(start, np.float64) + direction * run * (step + 0.5)
            self.box(centre, np.array([run, width, rise * (step + 1)]), yaw)
        return np.asarray(start, np.float64) + direction * run * steps / 2 + [0.0, 0.0, rise * steps / 2]

    def scene(self) -> PlanarScene:
        return PlanarScene(np.stack(self.corners), np.stack(self.uv), np.array(self.photo))


def _room(builder: _Builder, rng: np.random.Generator) -> dict[str, Any]:
    width, depth, height = rng.uniform(4.0, 9.0), rng.uniform(4.0, 9.0), rng.uniform(2.5, 4.0)
    builder.quad([0, 0, 0], [width, 0, 0], [0, depth, 0])  # floor
    builder.quad([0, 0, height], [0, depth, 0], [width, 0, 0])  # ceiling
    builder.quad([0, 0, 0], [width, 0, 0], [0, 0, height])
    builder.quad([width, 0, 0], [0, depth, 0], [0, 0, height])
    builder.quad([width, depth, 0], [-width, 0, 0], [0, 0, height])
    builder.quad([0, depth, 0], [0, -depth, 0], [0, 0, height])
    objects = []
    for _ in range(rng.integers(3, 9)):
        size = np.array([rng.uniform(0.3, 1.6), rng.uniform(0.3, 1.6), rng.uniform(0.3, 2.0)])
        centre = np.array([rng.uniform(0.8, width - 0.8), rng.uniform(0.8, depth - 0.8), 0.0])
        builder.box(centre, size, rng.uniform(0, math.pi))
        if rng.random() < 0.3:  # something on top
            top = size * np.array([rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.8), rng.uniform(0.2, 0.6)])
            builder.box(centre + np.array([0, 0, size[2]]), top, rng.uniform(0, math.pi))
        objects.append(centre + np.array([0, 0, size[2] / 2]))
    if rng.random() < 0.5:
        steps, x = int(rng.integers(4, 11)), rng.uniform(1, width - 1)
        objects.append(builder.stairs([x, 0.0, 0.0], math.pi / 2, steps, 0.17, 0.28, rng.uniform(0.8, 1.6)))
    return {"bounds": (np.array([0.5, 0.5]), np.array([width - 0.5, depth - 0.5])), "targets": objects,
            "heights": (1.0, min(2.0, height - 0.4))}  # fmt: skip


def _street(builder: _Builder, rng: np.random.Generator) -> dict[str, Any]:
    street, length = rng.uniform(8.0, 16.0), rng.uniform(40.0, 70.0)
    builder.quad([-20, -20, 0], [length + 40, 0, 0], [0, street + 40, 0])  # the ground
    targets = []
    for side in (0, 1):
        x = 0.0
        while x < length:
            width, height, setback = rng.uniform(4, 11), rng.uniform(5, 16), rng.uniform(0, 3)
            front = -setback if side == 0 else street + setback
            thickness = 10.0
            centre_y = front - thickness / 2 if side == 0 else front + thickness / 2
            builder.box(np.array([x + width / 2, centre_y, 0]), np.array([width, thickness, height]), 0.0)
            for _ in range(rng.integers(0, 4)):  # balconies, bays, shop fronts
                size = np.array([rng.uniform(1, min(4, width)), rng.uniform(0.3, 1.2), rng.uniform(0.8, 3)])
                level = rng.uniform(0, max(height - size[2], 0))
                centre = [x + rng.uniform(size[0] / 2, width - size[0] / 2),
                          front + (size[1] / 2 if side == 0 else -size[1] / 2), level]  # fmt: skip
                builder.box(np.array(centre), size, 0.0, bottom=level > 0)
            targets.append(np.array([x + width / 2, front, rng.uniform(1.5, min(height, 6.0))]))
            x += width
    for _ in range(rng.integers(0, 5)):  # kiosks, parked vans, bins
        size = np.array([rng.uniform(0.6, 4.5), rng.uniform(0.6, 2.0), rng.uniform(0.8, 2.4)])
        builder.box(np.array([rng.uniform(0, length), rng.uniform(1, street - 1), 0]), size, rng.uniform(0, math.pi))
    return {"bounds": (np.array([0.0, 1.5]), np.array([length, street - 1.5])), "targets": targets,
            "heights": (1.4, 3.0)}  # fmt: skip


def random_scene(rng: np.random.Generator, photo_sizes: Sequence[tuple[int, int]]) -> tuple[PlanarScene, dict]:
    """A room (with boxes and perhaps stairs) or a street of facades, half of each, textured with crops of photos
    of sizes ``photo_sizes`` ``(H, W)``; also returns the layout that :func:`camera_sampler` places cameras in:
    ``bounds`` (the ``(x, y)`` box cameras stand in), ``heights`` (their range) and ``targets`` (points to look at)."""
    builder = _Builder(rng, photo_sizes)
    kind = "room" if rng.random() < 0.5 else "street"
    layout = (_room if kind == "room" else _street)(builder, rng)
    return builder.scene(), layout


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """The world-to-camera pose :math:`(4, 4)` (OpenCV frame) of a camera at ``eye`` looking at ``target``, its
    ``x`` axis level (world ``z`` up) before it is rolled by ``roll`` radians about the viewing direction."""
    forward = np.asarray(target, np.float64) - np.asarray(eye, np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        raise ValueError("look_at: the viewing direction is vertical, so 'level' is undefined")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = math.cos(roll), math.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward])
    pose[:3, 3] = -pose[:3, :3] @ np.asarray(eye, np.float64)
    return pose


def camera_sampler(
    rng: np.random.Generator, layout: dict, size: tuple[int, int]
) -> Callable[[], tuple[np.ndarray, np.ndarray]]:
    """A function that draws one camera around a target of the layout, the same target every call: intrinsics
    :math:`(3, 3)` (COLMAP convention, a 45-80 degree horizontal field of view) and pose :math:`(4, 4)`.

    Half of the scenes orbit the target, from anywhere in the layout's bounds at least 1 m from it (so viewing
    directions and distances differ widely); the others walk towards it from one start (forward motion, the street
    pair's hard case).

    Raises:
        RuntimeError: no position at least 1 m from the target in 1,000 draws.
    """
    height, width = size
    low, high = layout["bounds"]
    target = layout["targets"][int(rng.integers(len(layout["targets"])))]
    forward = rng.random() < 0.5
    start = rng.uniform(low, high)

    def camera() -> tuple[np.ndarray, np.ndarray]:
        for _ in range(1000):
            if forward:
                xy = start + rng.uniform(0.0, 0.7) * (target[:2] - start) + rng.normal(0.0, 0.3, 2)
            else:
                xy = rng.uniform(low, high)
            eye = np.array([*np.clip(xy, low, high), rng.uniform(*layout["heights"])])
            if np.linalg.norm(eye[:2] - target[:2]) >= 1.0:
                break
        else:
            raise RuntimeError(f"no camera position 1 m or more from the target {target} in 1,000 draws")
        focal = width / 2 / math.tan(math.radians(rng.uniform(45.0, 80.0)) / 2)
        K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])
        return K, look_at(eye, target + rng.normal(0.0, 0.4, 3), roll=rng.normal(0.0, math.radians(6)))

    return camera


def open_renderer(size: tuple[int, int]) -> Any:
    """pyrender's offscreen renderer of ``size`` ``(H, W)`` through OSMesa (no display, no GPU).

    PyOpenGL chooses its platform when it is first imported, from ``PYOPENGL_PLATFORM``: set it to ``osmesa``
    before (``rdn-kornia render-scenes`` does).

    Raises:
        ImportError: ``PYOPENGL_PLATFORM`` is not ``osmesa``, or pyrender, a PyOpenGL with OSMesa contexts
            (>= 3.1.4; pyrender itself pins 3.1.0) or the OSMesa library is missing, with the commands that install
            them.
    """
    if os.environ.get("PYOPENGL_PLATFORM") != "osmesa":
        raise ImportError("rendering goes through OSMesa: set PYOPENGL_PLATFORM=osmesa before OpenGL is imported")
    install = "pip install 'rdn-kornia[render]' 'PyOpenGL==3.1.7' and apt-get install libosmesa6"
    try:
        import pyrender
        from OpenGL import osmesa
    except ImportError as error:
        raise ImportError(f"rendering needs pyrender and PyOpenGL with OSMesa ({install}): {error}") from error
    if not hasattr(osmesa, "OSMesaCreateContextAttribs"):
        raise ImportError(f"PyOpenGL is too old for pyrender's OSMesa contexts (it needs >= 3.1.4): {install}")
    return pyrender.OffscreenRenderer(size[1], size[0])


def _scene_graph(scene: PlanarScene, textures: Sequence[Image.Image]) -> Any:
    import pyrender

    graph = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 1.0], ambient_light=[0.0, 0.0, 0.0])
    primitives = []
    for photo in np.unique(scene.photo):
        quads = np.flatnonzero(scene.photo == photo)
        material = pyrender.MetallicRoughnessMaterial(
            baseColorTexture=pyrender.Texture(source=textures[photo], source_channels="RGB"),
            metallicFactor=0.0,
            roughnessFactor=1.0,
        )
        offsets = 4 * np.arange(len(quads))[:, None]
        faces = np.concatenate([offsets + [0, 1, 2], offsets + [0, 2, 3]])
        primitives.append(
            pyrender.Primitive(
                positions=scene.corners[quads].reshape(-1, 3).astype(np.float32),
                indices=faces.astype(np.uint32),
                texcoord_0=scene.uv[quads].reshape(-1, 2).astype(np.float32),
                material=material,
            )
        )
    graph.add(pyrender.Mesh(primitives))
    return graph


_OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def _render_view(
    renderer: Any, graph: Any, K: np.ndarray, pose: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Colour :math:`(H, W, 3)` uint8 and depth :math:`(H, W)` float32 of one camera, with its own lighting (an
    ambient part and a directional light from a random direction above the horizon)."""
    import pyrender

    camera = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], znear=0.05, zfar=500.0)
    camera_node = graph.add(camera, pose=np.linalg.inv(pose) @ _OPENCV_TO_OPENGL)
    graph.ambient_light = np.full(3, rng.uniform(0.35, 0.8))
    azimuth, elevation = rng.uniform(0, 2 * math.pi), rng.uniform(0.3, 1.4)
    direction = -np.array([math.cos(azimuth) * math.cos(elevation), math.sin(azimuth) * math.cos(elevation),
                           math.sin(elevation)])  # fmt: skip
    light_pose = look_at(np.zeros(3), direction)
    light = pyrender.DirectionalLight(color=np.ones(3), intensity=rng.uniform(1.0, 4.0))
    light_node = graph.add(light, pose=np.linalg.inv(light_pose) @ _OPENCV_TO_OPENGL)
    colour, depth = renderer.render(graph, flags=pyrender.RenderFlags.SKIP_CULL_FACES)
    graph.remove_node(camera_node)
    graph.remove_node(light_node)
    return np.ascontiguousarray(colour[..., :3]), depth.astype(np.float32)


def view_overlap(
    depths: Sequence[np.ndarray], intrinsics: np.ndarray, poses: np.ndarray, max_depth_error: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """Pair statistics from exact depth, in the roles of D2-Net's (not its formulas, which count SfM points).

    Args:
        depths: the views' depth maps :math:`(H, W)`, 0 where nothing was hit.
        intrinsics: :math:`(V, 3, 3)`, COLMAP's convention.
        poses: world-to-camera :math:`(V, 4, 4)`.
        max_depth_error: the visibility test of :func:`~rdn_kornia.data.megadepth.depth_correspondences`.

    Returns:
        ``overlap`` :math:`(V, V)`: the smaller of the two shares of a view's stride-16 grid (sky included) that
        lands visibly in the other view, -1 on the diagonal; ``scale_ratio`` :math:`(V, V)`: the larger of the two
        directions' medians, over those points, of ``max(s0 / s1, s1 / s0)`` with ``s = depth / focal`` (1 where
        no point is shared).
    """
    if not len(depths) == len(intrinsics) == len(poses):
        raise ValueError(f"{len(depths)} depth maps, {len(intrinsics)} intrinsics and {len(poses)} poses")
    count = len(depths)
    share = np.zeros((count, count))
    ratio = np.ones((count, count))
    tensors = [torch.from_numpy(depth).double() for depth in depths]
    for i in range(count):
        height, width = depths[i].shape
        points = grid_points(height, width, _OVERLAP_STRIDE, dtype=torch.float64)
        for j in range(count):
            if i == j:
                continue
            T = torch.from_numpy(poses[j] @ np.linalg.inv(poses[i]))
            K0, K1 = torch.from_numpy(intrinsics[i]), torch.from_numpy(intrinsics[j])
            points1, valid = depth_correspondences(points, tensors[i], tensors[j], K0, K1, T, max_depth_error)
            share[i, j] = float(valid.double().mean())
            if valid.any():
                z0, _ = interpolate_depth(tensors[i], points[valid])
                z1, _ = interpolate_depth(tensors[j], points1[valid])  # within max_depth_error of the projected z
                scale = (z0 / K0[0, 0]) / (z1 / K1[0, 0])
                ratio[i, j] = float(torch.maximum(scale, 1 / scale).median())
    overlap = np.minimum(share, share.T)
    np.fill_diagonal(overlap, -1.0)
    return overlap, np.maximum(ratio, ratio.T)


def _load_textures(photos: Sequence[Path]) -> list[Image.Image]:
    textures = []
    for path in photos:
        image = Image.open(path).convert("RGB")
        image.thumbnail((_TEXTURE_SIDE, _TEXTURE_SIDE))
        textures.append(image)
    return textures


def _write_scene(
    root: Path, name: str, views: Sequence[tuple[np.ndarray, np.ndarray]], intrinsics: np.ndarray, poses: np.ndarray
) -> None:
    image_dir = root / "Undistorted_SfM" / name / "images"
    depth_dir = root / "phoenix" / "S6" / "zl548" / "MegaDepth_v1" / name / "dense0" / "depths"
    image_dir.mkdir(parents=True)
    depth_dir.mkdir(parents=True)
    image_paths, depth_paths = [], []
    for index, (colour, depth) in enumerate(views):
        image_path, depth_path = image_dir / f"{index:04d}.jpg", depth_dir / f"{index:04d}.h5"
        Image.fromarray(colour).save(image_path, quality=_JPEG_QUALITY)
        with h5py.File(depth_path, "w") as file:
            file.create_dataset("depth", data=depth, compression="gzip")
        image_paths.append(image_path.relative_to(root).as_posix())
        depth_paths.append(depth_path.relative_to(root).as_posix())
    overlap, scale_ratio = view_overlap([depth for _, depth in views], intrinsics, poses)
    np.savez(
        root / "scene_info" / f"{name}.npz",
        image_paths=object_array(image_paths),
        depth_paths=object_array(depth_paths),
        intrinsics=intrinsics,
        poses=poses,
        overlap_matrix=overlap,
        scale_ratio_matrix=scale_ratio,
    )


def _good_view(depth: np.ndarray) -> bool:
    seen = depth > 0
    return seen.mean() >= _MIN_COVERAGE and float(depth[seen].min()) >= _MIN_DEPTH


def render_parallax_dataset(
    root: str | Path,
    train_photos: Sequence[str | Path],
    val_photos: Sequence[str | Path],
    train_scenes: int = 200,
    val_scenes: int = 16,
    views: int = 6,
    size: tuple[int, int] = (384, 512),
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Render ``train_scenes`` scenes textured with ``train_photos`` and ``val_scenes`` with ``val_photos``, each
    seen by ``views`` cameras of ``size`` ``(H, W)``, into ``root`` in D2-Net's MegaDepth layout (see the module).

    ``root`` must not exist or be empty: the dataset is written beside it and moved there when complete.
    ``progress(done, total)`` is called after every scene.

    Raises:
        FileExistsError: ``root`` holds files.
        ValueError: no photos for a split that has scenes, or fewer than 2 views.
        ImportError: rendering is not available here (:func:`open_renderer`).
        RuntimeError: a scene whose cameras gave too few good views (nothing is written then).
    """
    root = Path(root)
    if root.exists() and any(root.iterdir()):
        raise FileExistsError(f"{root} is not empty: render into a new folder")
    if views < 2:
        raise ValueError(f"views must be >= 2 (pairs are drawn within a scene), got {views}")
    splits = {"train": (list(train_photos), train_scenes), "valid": (list(val_photos), val_scenes)}
    for split, (photos, scenes) in splits.items():
        if scenes > 0 and not photos:
            raise ValueError(f"{scenes} {split} scenes asked for, but no {split} photos given")
    open_renderer((32, 32)).delete()  # fails now, before any file is written, where rendering cannot work
    total, done = train_scenes + val_scenes, 0
    with atomic_folder(root) as staging:
        (staging / "scene_info").mkdir()
        for split, (photos, scenes) in splits.items():
            textures = _load_textures(photos)
            sizes = [(texture.height, texture.width) for texture in textures]
            names = [f"{split}_{index:04d}" for index in range(scenes)]
            for index, name in enumerate(names):
                rng = np.random.default_rng([seed, 0 if split == "train" else 1, index])
                views_of_scene = _render_scene(rng, name, textures, sizes, views, size)
                _write_scene(staging, name, *views_of_scene)
                done += 1
                if progress is not None:
                    progress(done, total)
            (staging / f"{split}_scenes.txt").write_text("".join(f"{name}\n" for name in names))
        settings = {"train_scenes": train_scenes, "val_scenes": val_scenes, "views": views, "size": list(size),
                    "seed": seed, "train_photos": [str(p) for p in train_photos],
                    "val_photos": [str(p) for p in val_photos]}  # fmt: skip
        (staging / "parallax.json").write_text(json.dumps(settings, indent=1) + "\n")
    return root


def _render_scene(
    rng: np.random.Generator,
    name: str,
    textures: Sequence[Image.Image],
    sizes: Sequence[tuple[int, int]],
    views: int,
    size: tuple[int, int],
) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
    """``views`` good views of one random scene: (colour, depth) pairs, intrinsics :math:`(V, 3, 3)`, poses
    :math:`(V, 4, 4)`."""
    scene, layout = random_scene(rng, sizes)
    camera = camera_sampler(rng, layout, size)
    renderer = open_renderer(size)  # a renderer per scene: one renderer keeps every scene's textures it has drawn
    try:
        graph = _scene_graph(scene, textures)
        rendered, intrinsics, poses = [], [], []
        for _ in range(_MAX_TRIES * views):
            K, pose = camera()
            view = _render_view(renderer, graph, K, pose, rng)
            if _good_view(view[1]):
                rendered.append(view)
                intrinsics.append(K)
                poses.append(pose)
            if len(rendered) == views:
                return rendered, np.stack(intrinsics), np.stack(poses)
    finally:
        renderer.delete()
    raise RuntimeError(
        f"scene {name}: {_MAX_TRIES * views} cameras gave {len(rendered)} views that see a surface at >= "
        f"{_MIN_DEPTH} m over {_MIN_COVERAGE:.0%} of the image"
    )
