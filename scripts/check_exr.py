#!/usr/bin/env python3
"""Open a Glimpse frame EXR with the OpenEXR reference library and check it.

Checks that the file opens, that it has exactly the channels R, G, B, Z (FLOAT), id and class
(UINT), the compression is lossless, the data window has the expected size, and optionally that
one pixel holds the expected values and that the camera header attributes are exact.

    pip install OpenEXR
    python3 scripts/check_exr.py frame.exr --size 640x360 \
        --pixel 17,9 --values R,G,B,Z,id,class --camera px,py,pz,qx,qy,qz,qw,yfov_deg

Exit status 0 when every check passes, 1 otherwise (with the reason on stderr).
"""

import argparse
import math
import sys

import numpy as np
import OpenEXR

EXPECTED = {"R": np.float32, "G": np.float32, "B": np.float32, "Z": np.float32, "id": np.uint32,
            "class": np.uint32}
LOSSLESS = {"NO_COMPRESSION", "RLE_COMPRESSION", "ZIPS_COMPRESSION", "ZIP_COMPRESSION",
            "PIZ_COMPRESSION"}

def frame_attribute(header):
    """The `glimpse.frame` string attribute as a dict (one `key=value` per line)."""
    text = header.get("glimpse.frame")
    if text is None:
        fail("header attribute glimpse.frame is missing")
    if isinstance(text, bytes):
        text = text.decode()
    fields = {}
    for line in str(text).splitlines():
        if line.strip():
            key, _, value = line.partition("=")
            fields[key.strip()] = value.strip()
    for key in ["format", "camera.position", "camera.rotation", "camera.yfov_deg", "camera.size",
                "checksum"]:
        if key not in fields:
            fail(f"glimpse.frame has no {key}")
    return fields


def fail(message):
    print(f"check_exr: FAIL: {message}", file=sys.stderr)
    sys.exit(1)


def same(expected, actual, is_float):
    if is_float:
        e, a = float(expected), float(actual)
        if math.isnan(e):
            return math.isnan(a)
        # f32 samples: compare at f32 precision.
        return np.float32(e) == np.float32(a)
    return int(expected) == int(actual)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("path")
    ap.add_argument("--size", help="WxH expected")
    ap.add_argument("--pixel", help="x,y of the pixel to check")
    ap.add_argument("--values", help="R,G,B,Z,id,class expected at --pixel")
    ap.add_argument("--camera", help="px,py,pz,qx,qy,qz,qw,yfov_deg expected, exactly")
    args = ap.parse_args()

    try:
        f = OpenEXR.File(args.path, separate_channels=True)
    except Exception as e:  # the reference library refused the file
        fail(f"OpenEXR cannot open {args.path}: {e}")

    header = f.header()
    channels = f.channels()
    names = set(channels.keys())
    if names != set(EXPECTED):
        fail(f"channels are {sorted(names)}, expected {sorted(EXPECTED)}")
    for name, dtype in EXPECTED.items():
        if channels[name].pixels.dtype != dtype:
            fail(f"channel {name} has type {channels[name].pixels.dtype}, expected {dtype.__name__}")

    compression = str(header.get("compression"))
    if not any(c in compression for c in LOSSLESS):
        fail(f"compression {compression} is not lossless")

    (x0, y0), (x1, y1) = header["dataWindow"]
    width, height = int(x1 - x0 + 1), int(y1 - y0 + 1)
    for name in EXPECTED:
        if channels[name].pixels.shape != (height, width):
            fail(f"channel {name} has shape {channels[name].pixels.shape}, expected {(height, width)}")
    if args.size:
        w, h = (int(v) for v in args.size.lower().split("x"))
        if (w, h) != (width, height):
            fail(f"size is {width}x{height}, expected {w}x{h}")
    meta = frame_attribute(header)
    if [int(v) for v in meta["camera.size"].split()] != [width, height]:
        fail(f"camera.size {meta['camera.size']} does not match the data window {width}x{height}")

    if args.pixel:
        px, py = (int(v) for v in args.pixel.split(","))
        expected = args.values.split(",")
        for (name, dtype), want in zip(EXPECTED.items(), expected):
            got = channels[name].pixels[py, px]
            if not same(want, got, dtype == np.float32):
                fail(f"pixel ({px},{py}) channel {name} is {got!r}, expected {want}")

    if args.camera:
        got = [float(v) for v in (meta["camera.position"].split() + meta["camera.rotation"].split()
                                  + meta["camera.yfov_deg"].split())]
        want = [float(v) for v in args.camera.split(",")]
        if got != want:  # doubles, written in round-trip form: exact
            fail(f"camera is {got}, expected {want}")

    print(f"check_exr: OK: {args.path}: {width}x{height}, channels {sorted(names)}, {compression}")


if __name__ == "__main__":
    main()
