"""RDN: a region-based descriptor network for uniformly sampled keypoints, as kornia local features."""

from .feature import DenseGridDetector, RDNDescriptor, RDNFeature
from .matcher import RDNMatcher
from .models import FEN, HFFM, RDN, load_r2d2_weights, sample_descriptors
from .weights import load_rdn, save_rdn

__all__ = [
    "FEN",
    "HFFM",
    "RDN",
    "DenseGridDetector",
    "RDNDescriptor",
    "RDNFeature",
    "RDNMatcher",
    "load_r2d2_weights",
    "load_rdn",
    "sample_descriptors",
    "save_rdn",
]
__version__ = "0.1.0"
