"""Writes nyu_unidepth_demo.h5: the UniDepth NYUv2 demo frame in the sparse-to-dense HDF5 layout.

Run with Debian's python3-h5py (libhdf5 1.10) and python3-pil from the workspace root:
    /usr/bin/python3 tests/data/nyu_h5/make_fixture.py
Source frame: tests/data/frames/nyuv2/lpiccinelli-eth_UniDepth/assets/demo/{rgb.png, depth.png}
(see tests/data/frames/README.md). Layout as in the sparse-to-dense NYU files read by
data/nyu.py: `rgb` uint8 (3, 480, 640) and `depth` float32 (480, 640) in metres
(= depth.png / 1000, 0 = no measurement). Stored chunked with shuffle + gzip to keep
the file small; the original files are contiguous, as is the second, cropped file
(nyu_unidepth_demo_crop_contiguous.h5, rows 200..248 and columns 300..364 of the frame).
"""
import os
import sys

import h5py
import numpy as np
from PIL import Image

root = sys.argv[1] if len(sys.argv) > 1 else "tests/data/frames"
demo = os.path.join(root, "nyuv2/lpiccinelli-eth_UniDepth/assets/demo")
rgb = np.array(Image.open(os.path.join(demo, "rgb.png")).convert("RGB"))  # (480, 640, 3)
depth = np.array(Image.open(os.path.join(demo, "depth.png"))).astype(np.float32) / 1000.0
assert rgb.shape == (480, 640, 3) and depth.shape == (480, 640), (rgb.shape, depth.shape)
out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "nyu_unidepth_demo.h5")
with h5py.File(out, "w") as f:
    f.create_dataset("rgb", data=rgb.transpose(2, 0, 1), chunks=(3, 120, 160),
                     compression="gzip", compression_opts=9, shuffle=True)
    f.create_dataset("depth", data=depth, chunks=(120, 160),
                     compression="gzip", compression_opts=9, shuffle=True)
# The original files are contiguous: a second, small file in that layout (rows 200..248,
# columns 300..364 of the same frame) exercises the contiguous path of the reader.
out_c = os.path.join(os.path.dirname(out), "nyu_unidepth_demo_crop_contiguous.h5")
with h5py.File(out_c, "w") as f:
    f.create_dataset("rgb", data=np.ascontiguousarray(rgb[200:248, 300:364].transpose(2, 0, 1)))
    f.create_dataset("depth", data=depth[200:248, 300:364])
print(out_c, os.path.getsize(out_c), "bytes")
print(out, os.path.getsize(out), "bytes;", int((depth > 0).sum()), "valid depth px,",
      float(depth[depth > 0].min()), "-", float(depth.max()), "m")
