#!/usr/bin/env python3
"""Writes a valid two-frame, 8x6 recording packed as the `recording` fuzz target reads it
(files in its order, joined by the 5-byte separator) into DIR/seed-valid. Needs Pillow."""
import io
import sys
from pathlib import Path

from PIL import Image

SEPARATOR = b"\xffLGF\xff"


def png(mode, size, value):
    buf = io.BytesIO()
    Image.new(mode, size, value).save(buf, format="PNG")
    return buf.getvalue()


def main():
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "corpus/recording")
    out.mkdir(parents=True, exist_ok=True)
    w, h = 8, 6
    files = [
        b'{"format": "loggrip-recording/1", "width": 8, "height": 6, "fx": 5.0, "fy": 5.0,'
        b' "cx": 4.0, "cy": 3.0, "depth_scale": 1000.0}',
        b"# rgb\n0.000000 rgb/0.png\n0.066000 rgb/0.png\n",
        b"0.000000 depth/0.png\n0.066000 depth/0.png\n",
        b"0.000000 0 0 2 0 0 0 1\n0.066000 0 0 2 0 0 0 1\n",
        b'{"logs": [{"id": 1, "small_end": [0.1, 0, 0], "large_end": [-0.1, 0, 0],'
        b' "small_diameter_m": 0.1, "large_diameter_m": 0.12}]}',
        b"0.000000 mask/0.png\n",
        png("RGB", (w, h), (90, 60, 30)),
        png("I;16", (w, h), 1500),
        png("I;16", (w, h), 1),
    ]
    (out / "seed-valid").write_bytes(SEPARATOR.join(files))


if __name__ == "__main__":
    main()
