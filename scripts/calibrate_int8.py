"""Measure FEN's int8 activation ranges of the shipped weights and write them where ``int8=True`` reads them.

    rdn-kornia corpus data/corpus && python scripts/calibrate_int8.py data/corpus

For each shipped model (or those of ``--weights``), :func:`rdn_kornia.models.int8.calibrate_int8` runs the
optimised float32 network on the corpus's train-split training photos (``split_evenly``'s train part: never the
validation photos that chose checkpoints, never a test or reserved image), each shrunk to ``--max-size``, and the
ranges go to ``rdn_kornia/pretrained/int8_calibration.json`` by the weights' digest, with the photos and the
quantile of each entry. Weights already there are kept unless named in ``--weights``; their entries are replaced.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rdn_kornia import RDNFeature
from rdn_kornia.data.corpus import corpus_images
from rdn_kornia.data.homography import VAL_FRACTION, split_evenly
from rdn_kornia.files import atomic_output
from rdn_kornia.image import read_image
from rdn_kornia.models.int8 import CALIBRATION_QUANTILE, calibrate_int8
from rdn_kornia.weights import INT8_CALIBRATION, PRETRAINED


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("corpus", type=Path, help="a built corpus (rdn-kornia corpus)")
    parser.add_argument("--weights", nargs="+", help="shipped names (default: all)")
    parser.add_argument("--images", type=int, default=16, help="training photos to calibrate on, evenly spaced")
    parser.add_argument("--max-size", type=int, default=640, help="each photo's long side")
    parser.add_argument("--quantile", type=float, default=CALIBRATION_QUANTILE)
    args = parser.parse_args()

    train, _ = split_evenly(corpus_images(args.corpus), VAL_FRACTION, str(args.corpus))
    step = max(1, len(train) // args.images)
    photos = train[::step][: args.images]
    images = [read_image(path, args.max_size) for path in photos]
    calibration = json.loads(INT8_CALIBRATION.read_text()) if INT8_CALIBRATION.is_file() else {"weights": {}}
    how = {
        "quantile": args.quantile,
        "max_size": args.max_size,
        "photos": [path.name for path in photos],
        "recipe": f"python scripts/calibrate_int8.py <corpus> --weights <name> --images {args.images} "
        f"--max-size {args.max_size} --quantile {args.quantile}",
    }
    for name in args.weights or list(PRETRAINED):
        descriptor = RDNFeature.from_pretrained(name, bf16=False).descriptor
        ranges = calibrate_int8(descriptor.rdn.fen, images, args.quantile)
        calibration["weights"][descriptor.weights_sha256] = {"name": name, "ranges": [list(r) for r in ranges], **how}
        print(f"{name}: {', '.join(f'[{low:.2f}, {high:.2f}]' for low, high in ranges)}")
    with atomic_output(INT8_CALIBRATION) as temporary:
        temporary.write_text(json.dumps(calibration, indent=1) + "\n")
    print(f"wrote {INT8_CALIBRATION}")


if __name__ == "__main__":
    main()
