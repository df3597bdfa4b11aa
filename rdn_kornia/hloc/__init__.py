"""RDN for hloc: ``features.h5`` from an image folder and ``matches.h5`` from a pairs file, in hloc's layout.

hloc's pipelines (Aachen Day-Night localisation, SfM with COLMAP) read these files without a patch. What hloc users
get from RDN:

- **Grid keypoints.** RDN describes a uniform grid (pixel ``stride * i + stride // 2`` of the resized image,
  widened evenly above ``max_keypoints``), not detected corners; every ``scores`` value is 1. The grid is dense and
  repeatable, so matching with ``mnn`` gives many matches for RANSAC / COLMAP to verify.
- **Original-image pixel coordinates.** Images are shrunk to ``max_size`` on their long side (hloc's
  ``resize_max`` rule) before extraction, and keypoints are mapped back with hloc's rule
  ``(kp + 0.5) * original / resized - 0.5`` per axis: pixel-centre coordinates of the file on disk (the centre of
  the top-left pixel is (0, 0)), as hloc's own extractors write them.
- ``features.h5``: one group per image path relative to the image folder (``'/'`` in a name makes nested groups),
  holding ``keypoints`` :math:`(N, 2)` (``keypoints.attrs['uncertainty']`` as hloc writes it), ``descriptors``
  :math:`(D, N)` (transposed), ``scores`` :math:`(N)` and ``image_size`` ``(W, H)`` of the original image. Float
  arrays are float32, or float16 with ``float16=True`` (hloc's ``as_half``).
- ``matches.h5``: a group :func:`names_to_pair` ``(name0, name1)`` per pair with ``matches0`` :math:`(N_0)` (index
  into image 1, -1 unmatched; int16 as hloc writes it, int32 when image 1 has more keypoints than int16 can index)
  and ``matching_scores0`` :math:`(N_0)` float16 (cosine similarity of the matched descriptors, 0 unmatched).
- Both files carry a root attribute ``rdn_kornia_settings`` (JSON; hloc ignores it): what the results depend on.
- :func:`match_dense` (``rdn-kornia match-dense``) instead matches each pair from the images with
  :class:`~rdn_kornia.RDNMatcher` (guided matching, sub-pixel refinement) and writes both files, as hloc's dense
  matchers do: each image's keypoints of all its pairs merged into one set (:func:`merge_keypoints`), no
  descriptors, ``matches0`` indexing the merged keypoints (:mod:`rdn_kornia.hloc.dense`).

Extraction runs as Lightning ``predict``, so ``devices`` / ``strategy='ddp'`` / ``num_nodes`` spread it over
processes, GPUs and nodes (with several nodes the output folder must be shared). Both steps resume and survive a
kill at any moment: results go to shards ``<output>.rank<R>.h5`` beside the output, which are merged into a copy
of it that replaces it in one ``os.replace`` (:mod:`rdn_kornia.hloc.h5`); what is in the output is kept and
skipped, and the shards an interrupted run left are merged first. An output written with other settings, or not
by rdn-kornia, is refused and left unchanged unless ``overwrite`` (which starts afresh).

Examples:
    rdn-kornia extract --image-dir images/ --output feats-rdn-r1024.h5
    rdn-kornia extract --image-dir images/ --output feats.h5 --weights rdn.ckpt --devices 4 --strategy ddp
    rdn-kornia match-pairs --features feats-rdn-r1024.h5 --pairs pairs.txt --output matches.h5 --matcher mnn
    rdn-kornia match-dense --image-dir images/ --pairs pairs.txt --features feats-dense.h5 --matches matches.h5

From Python::

    from rdn_kornia import RDNFeature
    from rdn_kornia.hloc import extract_features, match_pairs

    extract_features("images/", "feats.h5", RDNFeature.from_pretrained(), max_size=1024)
    match_pairs("feats.h5", "pairs.txt", "matches.h5", matcher="mnn")
"""

from .dense import match_dense, merge_keypoints
from .extract import FeatureExtraction, ImageFolder, ShardedFeatureWriter, extract_features, feature_settings
from .h5 import list_h5_names, names_to_pair
from .match import match_descriptors, match_pairs, read_pairs

__all__ = [
    "FeatureExtraction",
    "ImageFolder",
    "ShardedFeatureWriter",
    "extract_features",
    "feature_settings",
    "list_h5_names",
    "match_dense",
    "match_descriptors",
    "match_pairs",
    "merge_keypoints",
    "names_to_pair",
    "read_pairs",
]
