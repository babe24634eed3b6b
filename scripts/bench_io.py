"""Reading a compressed 4D sequence in the order a tracking worker reads it.

    python scripts/bench_io.py [--frames 200] [--shape 160,160,120]

Writes a float32 4D .nii.gz of a breathing ellipsoid (the form many segmentation tools save
masks in), then reads it as one of two worker processes of `track` does: for every other
segment of 10 frames, the reference frame 0 and then the segment's frames. Prints the seconds
of those reads through bladder4d's reader (nibabel, random access by indexed_gzip) and through
Python's gzip module seeking to each frame (what nibabel does without indexed_gzip: every step
back decompresses the file again from its start), and their ratio.
"""

from __future__ import annotations

import argparse
import gzip
import tempfile
import time
from pathlib import Path

import nibabel as nib
import numpy as np

from bladder4d.io import open_sequence

SEGMENT = 10  # frames per tracking segment (track.segment_frames)


def breathing_ellipsoid(shape: tuple[int, int, int], frames: int) -> np.ndarray:
    """(X, Y, Z, T) float32 0/1: an ellipsoid swelling by 10 % along x, period 20 frames."""
    grid = np.indices(shape, dtype=np.float32).transpose(1, 2, 3, 0)
    centre = np.array(shape, dtype=np.float32) / 2
    semi = np.array(shape, dtype=np.float32) * [0.25, 0.19, 0.21]
    out = np.empty(shape + (frames,), dtype=np.float32)
    for t in range(frames):
        s = 1 + 0.1 * np.sin(2 * np.pi * t / 20)
        out[..., t] = (((grid - centre) / (semi * [s, 1, 1 / s])) ** 2).sum(-1) < 1
    return out


def worker_order(frames: int) -> list[int]:
    """The frames one of two workers reads, in its order."""
    order = []
    for start in range(1, frames, 2 * SEGMENT):
        order += [0, *range(start, min(start + SEGMENT, frames))]
    return order


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--shape", default="160,160,120")
    args = ap.parse_args()
    shape = tuple(int(v) for v in args.shape.split(","))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "seq.nii.gz"
        nib.save(nib.Nifti1Image(breathing_ellipsoid(shape, args.frames), np.eye(4)), str(path))
        order = worker_order(args.frames)

        seq = open_sequence(path)
        started = time.perf_counter()
        for t in order:
            seq.frame(t)
        ours = time.perf_counter() - started

        header = nib.load(str(path)).header
        offset, size = int(header.get_data_offset()), int(np.prod(shape)) * 4
        started = time.perf_counter()
        with gzip.open(path, "rb") as fh:
            for t in order:
                fh.seek(offset + t * size)
                frame = np.frombuffer(fh.read(size), dtype=np.float32)
                _ = frame > 0.5
        plain = time.perf_counter() - started
    mb = np.prod(shape) * 4 / 2**20
    print(f"{args.frames} frames of {shape} float32 ({mb:.0f} MB a frame), {len(order)} reads "
          f"by one worker: bladder4d {ours:.2f} s, gzip seeking {plain:.2f} s "
          f"({plain / ours:.1f}x)")


if __name__ == "__main__":
    main()
