"""The networks: FEN (low level), HFFM (context) and RDN (both, 256-D)."""

from .fen import FEN, load_r2d2_weights
from .hffm import HFFM
from .rdn import RDN, sample_descriptors

__all__ = ["FEN", "HFFM", "RDN", "load_r2d2_weights", "sample_descriptors"]
