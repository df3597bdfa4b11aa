"""Saving and loading RDN weights: exported files and Lightning checkpoints, always with ``weights_only=True``."""

from __future__ import annotations

from pathlib import Path

import torch

from .models import RDN

__all__ = ["DEFAULT_WEIGHTS", "weights_record", "export_checkpoint", "load_rdn", "save_rdn"]

_LIGHTNING_PREFIX = "rdn."
DEFAULT_WEIGHTS = Path(__file__).parent / "pretrained" / "rdn_builtin.pt"
"""The shipped default: trained from scratch on the built-in photos with ``conf/rdn_builtin.yaml``."""


def save_rdn(rdn: RDN, path: str | Path, metadata: dict | None = None, overwrite: bool = False) -> Path:
    """Write ``{'config', 'state_dict', 'metadata'}`` to ``path``; an existing file is kept unless ``overwrite``."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    if not any(isinstance(module, torch.nn.BatchNorm2d) for module in rdn.modules()):
        raise ValueError("this RDN has its BatchNorm folded (optimize_for_inference): save the network before folding")
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {key: value.detach().cpu().clone() for key, value in rdn.state_dict().items()}
    torch.save({"config": rdn.config, "state_dict": state, "metadata": metadata or {}}, path)
    return path


def load_rdn(path: str | Path | None = None) -> RDN:
    """Build an :class:`RDN` from a file written by :func:`save_rdn` or a Lightning checkpoint of ``RDNTraining``.

    ``None`` loads the shipped default weights (:data:`DEFAULT_WEIGHTS`); nothing is ever downloaded.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is unreadable or not an RDN checkpoint; the message names the file and the keys.
    """
    path = DEFAULT_WEIGHTS if path is None else Path(path)
    checkpoint = _read(path)
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        raise ValueError(f"{path} is not an RDN checkpoint: expected a dict with a 'state_dict' entry")
    if "config" in checkpoint:
        config, state = checkpoint["config"], checkpoint["state_dict"]
    else:  # a Lightning checkpoint: the module keeps the network as `self.rdn`
        hparams = checkpoint.get("hyper_parameters", {})
        config = {key: hparams[key] for key in ("mchan", "pool_sizes") if key in hparams}
        state = {
            key.removeprefix(_LIGHTNING_PREFIX): value
            for key, value in checkpoint["state_dict"].items()
            if key.startswith(_LIGHTNING_PREFIX)
        }
    rdn = RDN(mchan=int(config.get("mchan", 4)), pool_sizes=tuple(config.get("pool_sizes", (64, 32, 16, 8))))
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


def _read(path: Path) -> dict:
    if path == DEFAULT_WEIGHTS and not path.is_file():
        raise FileNotFoundError(f"the shipped weights {path} are missing: this installation of rdn_kornia lacks them")
    if not path.is_file():
        raise FileNotFoundError(f"RDN weights not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises several types for corrupt / non-tensor files
        raise ValueError(f"cannot read RDN weights {path}: {error}") from error


def weights_record(path: str | Path | None = None) -> dict:
    """How a weights file (default: the shipped one) was made: config, commit, steps, time, benchmark numbers."""
    return _read(DEFAULT_WEIGHTS if path is None else Path(path)).get("metadata", {})


def export_checkpoint(checkpoint: str | Path, output: str | Path, metadata: dict, overwrite: bool = False) -> Path:
    """Write the network of a Lightning checkpoint as a small weights file (no optimizer state) with ``metadata``.

    The training step and time are read from the checkpoint and added to ``metadata`` as ``steps``, ``epochs`` and
    ``train_seconds`` (when a ``Timer`` ran, as it does with ``trainer.max_time``).
    """
    state = _read(Path(checkpoint))
    timer = state.get("callbacks", {}).get("Timer", {}).get("time_elapsed", {})
    record = {"steps": state.get("global_step"), "epochs": state.get("epoch", -1) + 1, **metadata}
    if "train" in timer:
        record["train_seconds"] = round(float(timer["train"]), 1)
    return save_rdn(load_rdn(checkpoint), output, record, overwrite=overwrite)
