"""The small real sample in assets/brighton-sample: ``python scripts/make_brighton_sample.py SOURCE_IMAGES``.

Every photo of the Brighton Beach set (pierotofy/drone_dataset_brighton_beach, BSD-2-Clause),
downscaled to 800 px wide (JPEG quality 82), with its EXIF (GPS, capture time, focal length,
camera model) and DJI XMP (gimbal and flight angles, relative altitude) kept and the camera's
maker note dropped (the bulk of the EXIF, not read by ``vista import images``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
WIDTH, QUALITY = 800, 82
MAKER_NOTE, EXIF_IFD, GPS_IFD = 0x927C, 0x8769, 0x8825


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source", type=Path, help="the set's images/ folder (DJI_0018.JPG ...)")
    ap.add_argument("--out", type=Path, default=ROOT / "assets" / "brighton-sample" / "images")
    args = ap.parse_args()
    photos = sorted(args.source.glob("*.JPG"))
    if not photos:
        print(f"{args.source}: no .JPG photos", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    for path in photos:
        with Image.open(path) as im:
            exif = im.getexif()
            exif.get_ifd(EXIF_IFD).pop(MAKER_NOTE, None)
            exif.get_ifd(GPS_IFD)  # loaded, so that tobytes() writes it
            small = im.resize((WIDTH, round(im.height * WIDTH / im.width)), Image.LANCZOS)
            tmp = args.out / f".{path.name}.tmp"
            small.save(tmp, "JPEG", quality=QUALITY, exif=exif.tobytes(), xmp=im.info.get("xmp"))
            tmp.replace(args.out / path.name)
    print(f"wrote {len(photos)} photos to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
