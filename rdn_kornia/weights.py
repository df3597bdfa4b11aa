"""Saving and loading RDN weights: exported files and Lightning checkpoints, always with ``weights_only=True``."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import torch

from .files import atomic_output
from .models import RDN

__all__ = [
    "DEFAULT_WEIGHTS",
    "PRETRAINED",
    "INT8_CALIBRATION",
    "export_checkpoint",
    "int8_calibration",
    "load_rdn",
    "read_checkpoint",
    "resolve_weights",
    "save_rdn",
    "weights_record",
]

_LIGHTNING_PREFIX = "rdn."
_PRETRAINED_DIR = Path(__file__).parent / "pretrained"
#: the weights that ship inside the package, by name (nothing is ever downloaded)
PRETRAINED: dict[str, Path] = {
    "builtin": _PRETRAINED_DIR / "rdn_builtin.pt",  # from scratch on the built-in photos: conf/rdn_builtin.yaml
    # a lattice model fine-tuned from "builtin" on real photographs: conf/rdn_realphoto_m1.yaml (the faster option)
    "realphoto_m1": _PRETRAINED_DIR / "rdn_realphoto_m1.pt",
    # "realphoto_m1" widened to mchan 2, the start of the default: conf/rdn_realphoto.yaml
    "realphoto": _PRETRAINED_DIR / "rdn_realphoto.pt",
    # "realphoto" fine-tuned on the real-photo benchmark's range of warps (the default): conf/rdn_realphoto_wide_m2.yaml
    "realphoto_wide_m2": _PRETRAINED_DIR / "rdn_realphoto_wide_m2.pt",
    # the default fine-tuned on rendered 3D scenes mixed with homographies: conf/rdn_parallax.yaml (docs/weights.md)
    "parallax": _PRETRAINED_DIR / "rdn_parallax.pt",
    # mchan 1, a fusion of width 64, distilled from the default on the parallax mix: conf/rdn_parallax_m1.yaml (the fast
    # float32 option, docs/weights.md)
    "parallax_m1": _PRETRAINED_DIR / "rdn_parallax_m1.pt",
}
#: the name of the shipped default: the lattice model of FEN width mchan 2, trained on real photographs with rotations
#: to 45 degrees, scales 0.5-2 and strong perspective (``conf/rdn_realphoto_wide_m2.yaml``, from the ``"realphoto"``
#: weights)
DEFAULT_WEIGHTS = "realphoto_wide_m2"
#: FEN's int8 activation ranges of the shipped weights, by their digest (``scripts/calibrate_int8.py``)
INT8_CALIBRATION = _PRETRAINED_DIR / "int8_calibration.json"
_ZIP_MAGIC, _PICKLE_MAGIC = b"PK\x03\x04", b"\x80"


def resolve_weights(weights: str | Path) -> Path:
    """The file of ``weights``: a name of :data:`PRETRAINED` (e.g. ``"builtin"``) or a path.

    Raises:
        FileNotFoundError: a path that does not exist, or shipped weights missing from this installation.
    """
    if isinstance(weights, str) and weights in PRETRAINED:
        path = PRETRAINED[weights]
        if not path.is_file():
            raise FileNotFoundError(
                f"the shipped weights {path} are missing: this installation of rdn_kornia lacks them"
            )
        return path
    path = Path(weights)
    if not path.is_file():
        names = ", ".join(repr(name) for name in PRETRAINED)
        raise FileNotFoundError(f"RDN weights not found: {path} (not a file, nor a shipped name: {names})")
    return path


def read_checkpoint(path: str | Path, what: str = "RDN weights") -> dict:
    """Load a checkpoint file with ``torch.load(weights_only=True)``: no code in it ever runs.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is empty, not a PyTorch checkpoint, damaged, or holds objects other than tensors and
            plain containers (refused for safety); the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    with path.open("rb") as file:
        head = file.read(4)
    if not head:
        raise ValueError(f"cannot read {what} {path}: the file is empty (0 bytes), an interrupted download or copy?")
    if not head.startswith((_ZIP_MAGIC, _PICKLE_MAGIC)):
        raise ValueError(f"cannot read {what} {path}: not a PyTorch checkpoint (it starts with bytes {head!r})")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        raise ValueError(
            f"cannot read {what} {path}: it holds Python objects other than tensors and plain containers, which "
            "rdn_kornia refuses to load because loading them could run code"
        ) from error
    except Exception as error:  # torch raises several types for damaged archives
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise ValueError(f"cannot read {what} {path}: the file is damaged or truncated ({reason})") from error
    if not isinstance(checkpoint, dict):
        raise ValueError(f"{path} is not an RDN checkpoint: expected a dict, got {type(checkpoint).__name__}")
    return checkpoint


def save_rdn(rdn: RDN, path: str | Path, metadata: dict | None = None, overwrite: bool = False) -> Path:
    """Write ``{'config', 'state_dict', 'metadata'}`` to ``path``; an existing file is kept unless ``overwrite``."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    if not any(isinstance(module, torch.nn.BatchNorm2d) for module in rdn.modules()):
        raise ValueError("this RDN has its BatchNorm folded (optimize_for_inference): save the network before folding")
    state = {key: value.detach().cpu().clone() for key, value in rdn.state_dict().items()}
    with atomic_output(path) as partial:
        torch.save({"config": rdn.config, "state_dict": state, "metadata": metadata or {}}, partial)
    return path


def load_rdn(weights: str | Path = DEFAULT_WEIGHTS) -> RDN:
    """Build an :class:`RDN` from a file written by :func:`save_rdn` or a Lightning checkpoint of ``RDNTraining``.

    Args:
        weights: a name of :data:`PRETRAINED` (default: :data:`DEFAULT_WEIGHTS`) or a file path; nothing is
            ever downloaded.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is unreadable or not an RDN checkpoint; the message names the file and the keys.
    """
    path = resolve_weights(weights)
    checkpoint = read_checkpoint(path)
    if "state_dict" not in checkpoint or not isinstance(checkpoint["state_dict"], dict):
        raise ValueError(f"{path} is not an RDN checkpoint: expected a dict with a 'state_dict' entry")
    if "config" in checkpoint:
        config, state = checkpoint["config"], checkpoint["state_dict"]
    else:  # a Lightning checkpoint: the module keeps the network as `self.rdn`
        hparams = checkpoint.get("hyper_parameters", {})
        config = {
            key: hparams[key]
            for key in ("mchan", "pool_sizes", "lattice", "fusion_dim", "matchability", "offset_head")
            if key in hparams
        }
        state = {
            key.removeprefix(_LIGHTNING_PREFIX): value
            for key, value in checkpoint["state_dict"].items()
            if key.startswith(_LIGHTNING_PREFIX)
        }
    if config.get("offset_head"):
        raise ValueError(f"{path} holds a learned offset head, which this version of RDN no longer has")
    rdn = RDN(
        mchan=int(config.get("mchan", 4)),
        pool_sizes=tuple(config.get("pool_sizes", (64, 32, 16, 8))),
        lattice=bool(config.get("lattice", False)),  # files without the key pool every pixel
        fusion_dim=int(config.get("fusion_dim", 128)),  # and those without this one fuse at 128 channels
        matchability=bool(config.get("matchability", False)),
    )
    try:
        result = rdn.load_state_dict(state, strict=False)
    except RuntimeError as error:  # shapes that do not fit
        raise ValueError(f"{path} does not fit RDN(mchan={rdn.fen.mchan}): {error}") from error
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(
            f"{path} does not fit RDN(mchan={rdn.fen.mchan}): missing keys {result.missing_keys}, "
            f"unexpected keys {result.unexpected_keys}"
        )
    return rdn


def weights_record(weights: str | Path = DEFAULT_WEIGHTS) -> dict:
    """How a weights file (default: the shipped one) was made: config, commit, steps, time, benchmark numbers."""
    return read_checkpoint(resolve_weights(weights)).get("metadata", {})


def int8_calibration(weights_sha256: str) -> tuple[tuple[float, float], ...] | None:
    """The shipped int8 activation ranges (:meth:`FEN.quantize <rdn_kornia.models.FEN.quantize>`) of the weights
    with this digest (:attr:`RDNDescriptor.weights_sha256 <rdn_kornia.RDNDescriptor>`), or ``None`` if none ship."""
    if not INT8_CALIBRATION.is_file():
        return None
    entry = json.loads(INT8_CALIBRATION.read_text())["weights"].get(weights_sha256)
    return None if entry is None else tuple((low, high) for low, high in entry["ranges"])


def export_checkpoint(checkpoint: str | Path, output: str | Path, metadata: dict, overwrite: bool = False) -> Path:
    """Write the network of a Lightning checkpoint as a small weights file (no optimizer state) with ``metadata``.

    The training step and time are read from the checkpoint and added to ``metadata`` as ``steps``, ``epochs`` and
    ``train_seconds`` (when a ``Timer`` ran, as it does with ``trainer.max_time``).
    """
    state = read_checkpoint(checkpoint, "Lightning checkpoint")
    timer = state.get("callbacks", {}).get("Timer", {}).get("time_elapsed", {})
    record = {"steps": state.get("global_step"), "epochs": state.get("epoch", -1) + 1, **metadata}
    if "train" in timer:
        record["train_seconds"] = round(float(timer["train"]), 1)
    return save_rdn(load_rdn(checkpoint), output, record, overwrite=overwrite)
