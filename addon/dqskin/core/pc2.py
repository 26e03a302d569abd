# SPDX-License-Identifier: GPL-3.0-or-later
"""The ``.pc2`` point-cache format (numpy only): what Blender's Mesh Cache modifier reads.

Layout, little-endian, no padding::

    char[12]  signature   b"POINTCACHE2\\0"
    int32     version     1
    int32     points      N, vertices per sample
    float32   start       first frame of the cache
    float32   sampling    frames between two samples
    int32     samples     S
    float32   data[S][N][3]

A :class:`Writer` appends one sample (frame) at a time, so a bake never holds the whole
animation in memory, and fixes the sample count in the header when it is closed. It writes
to ``<path>.partial`` in the same folder and renames that over ``path`` only on
:meth:`Writer.close`, so an existing cache at ``path`` (which another object's Mesh Cache
modifier may be playing) stays whole until the new one is complete, and a discarded bake
leaves it exactly as it was.
"""
import os

import numpy as np

from . import checks

SIGNATURE = b"POINTCACHE2\0"
VERSION = 1
HEADER = np.dtype(
    [
        ("signature", "S12"),
        ("version", "<i4"),
        ("points", "<i4"),
        ("start", "<f4"),
        ("sampling", "<f4"),
        ("samples", "<i4"),
    ]
)
assert HEADER.itemsize == 32


def _check_points(points, count):
    """A sample (count, 3) as little-endian float32; ``count`` is the cache's point count."""
    return checks.vectors(points, "pc2: a sample", count, "<f4")


class Writer:
    """Write a ``.pc2`` file one sample at a time.

    ``Writer(path, point_count, start=1.0, sampling=1.0)``; ``add(points (N, 3))`` per frame;
    ``close()`` writes the final sample count and moves the finished file to ``path``
    (replacing any file there). Use it as a context manager. ``discard()`` closes and deletes
    only the partial file (``partial_path``): a cancelled bake leaves nothing behind and an
    earlier file at ``path`` untouched.
    """

    PARTIAL_SUFFIX = ".partial"

    def __init__(self, path, point_count, start=1.0, sampling=1.0):
        if int(point_count) <= 0:
            raise ValueError(f"pc2: point count must be positive, got {point_count}")
        if not (np.isfinite(start) and np.isfinite(sampling) and sampling > 0):
            raise ValueError(f"pc2: bad start {start} or sampling {sampling}")
        self.path = os.fspath(path)
        self.point_count = int(point_count)
        self.start = float(start)
        self.sampling = float(sampling)
        self.samples = 0
        # Same folder as the final file, so the rename in close() stays on one file system.
        self.partial_path = self.path + self.PARTIAL_SUFFIX
        self._file = open(self.partial_path, "wb")
        try:
            self._file.write(self._header().tobytes())
        except BaseException:
            self.discard()
            raise

    def _header(self):
        return np.array(
            [(SIGNATURE, VERSION, self.point_count, self.start, self.sampling, self.samples)],
            dtype=HEADER,
        )

    def add(self, points):
        """Append one sample: (N, 3) positions in the mesh object's local space."""
        self._file.write(_check_points(points, self.point_count).tobytes())
        self.samples += 1

    def close(self):
        """Finish the header and move the file into place (``os.replace``: atomic)."""
        if self._file is None:
            return
        try:
            self._file.seek(0)
            self._file.write(self._header().tobytes())
            self._file.close()
            self._file = None
            os.replace(self.partial_path, self.path)
        except BaseException:
            self.discard()
            raise

    def discard(self):
        """Close and delete the partial file; a file already at ``path`` is left alone."""
        if self._file is not None:
            self._file.close()
            self._file = None
        if os.path.exists(self.partial_path):
            os.remove(self.partial_path)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.discard()
        return False


def write(path, samples, start=1.0, sampling=1.0):
    """Write ``samples`` (S, N, 3) to ``path`` in one go."""
    samples = np.asarray(samples)
    if samples.ndim != 3 or samples.shape[0] == 0:
        raise ValueError(f"pc2: samples must be (S, N, 3) with S >= 1, got shape {samples.shape}")
    with Writer(path, samples.shape[1], start=start, sampling=sampling) as writer:
        for points in samples:
            writer.add(points)


def read(path):
    """Read a ``.pc2`` file: ``(samples (S, N, 3) float32, start, sampling)``."""
    with open(path, "rb") as f:
        raw = f.read()
    if len(raw) < HEADER.itemsize:
        raise ValueError(f"{path}: too short for a .pc2 header")
    header = np.frombuffer(raw, dtype=HEADER, count=1)[0]
    if header["signature"] != SIGNATURE.rstrip(b"\0") or header["version"] != VERSION:
        raise ValueError(f"{path}: not a version-1 .pc2 point cache")
    points, samples = int(header["points"]), int(header["samples"])
    expected = HEADER.itemsize + samples * points * 12
    if len(raw) != expected:
        raise ValueError(f"{path}: {len(raw)} bytes, the header promises {expected}")
    data = np.frombuffer(raw, dtype="<f4", offset=HEADER.itemsize).reshape(samples, points, 3)
    return data.astype(np.float32), float(header["start"]), float(header["sampling"])
