"""The networks: FEN (low level), HFFM (context) and RDN (both, 256-D)."""

from .fen import FEN, ConvReLU, OneDNNConv, load_r2d2_weights
from .fusion import fold_batch_norm, fuse_conv_relu, onednn_convolutions, optimize_for_inference
from .hffm import HFFM
from .rdn import RDN, RDNMaps, sample_descriptors

__all__ = [
    "FEN",
    "ConvReLU",
    "HFFM",
    "OneDNNConv",
    "RDN",
    "RDNMaps",
    "fold_batch_norm",
    "fuse_conv_relu",
    "load_r2d2_weights",
    "onednn_convolutions",
    "optimize_for_inference",
    "sample_descriptors",
]
