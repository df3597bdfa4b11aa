"""Saving and loading RDN weights: exported files and Lightning checkpoints, always with ``weights_only=True``."""

from __future__ import annotations

from pathlib import Path

import torch

from .models import RDN

__all__ = ["load_rdn", "save_rdn"]

_LIGHTNING_PREFIX = "rdn."


def save_rdn(rdn: RDN, path: str | Path, metadata: dict | None = None, overwrite: bool = False) -> Path:
    """Write ``{'config', 'state_dict', 'metadata'}`` to ``path``; an existing file is kept unless ``overwrite``."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {key: value.detach().cpu().clone() for key, value in rdn.state_dict().items()}
    torch.save({"config": rdn.config, "state_dict": state, "metadata": metadata or {}}, path)
    return path


def load_rdn(path: str | Path) -> RDN:
    """Build an :class:`RDN` from a file written by :func:`save_rdn` or a Lightning checkpoint of ``RDNTraining``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is unreadable or not an RDN checkpoint; the message names the file and the keys.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"RDN weights not found: {path}")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises several types for corrupt / non-tensor files
        raise ValueError(f"cannot read RDN weights {path}: {error}") from error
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
    result = rdn.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(
            f"{path} does not fit RDN(mchan={rdn.fen.mchan}): missing keys {result.missing_keys}, "
            f"unexpected keys {result.unexpected_keys}"
        )
    return rdn
