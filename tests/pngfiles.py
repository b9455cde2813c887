"""PNG files for the tests, written here with NumPy and zlib (no PNG library).

The rows are filtered with each of the five PNG filter types in turn, so a
decoder that reads them back must undo every filter; ``ihdr`` may claim a
size other than the data's, to make decompression-bomb headers.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

SIGNATURE = b"\x89PNG\r\n\x1a\n"
COLOUR_TYPES = {1: 0, 2: 4, 3: 2, 4: 6}  # channels -> IHDR colour type


def chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))


def ihdr(width: int, height: int, depth: int, colour_type: int) -> bytes:
    return chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, depth, colour_type, 0, 0, 0))


def _paeth(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def filtered_rows(image: np.ndarray) -> bytes:
    """The image's scanlines, big-endian, row r filtered with filter type r mod 5."""
    h, w, ch = image.shape
    bpp = ch * image.dtype.itemsize
    lines = image.astype(image.dtype.newbyteorder(">")).reshape(h, -1).view(np.uint8)
    lines = lines.astype(np.int64)
    out = []
    for r in range(h):
        x = lines[r]
        up = lines[r - 1] if r else np.zeros_like(x)
        left = np.concatenate([np.zeros(bpp, np.int64), x[:-bpp]])
        up_left = np.concatenate([np.zeros(bpp, np.int64), up[:-bpp]])
        ft = r % 5
        pred = [0 * x, left, up, (left + up) // 2, _paeth(left, up, up_left)][ft]
        out.append(bytes([ft]) + ((x - pred) % 256).astype(np.uint8).tobytes())
    return b"".join(out)


def write_png(path: Path, image: np.ndarray) -> Path:
    """(rows, cols, channels) uint8 or uint16 → a PNG of the matching colour type and depth."""
    h, w, ch = image.shape
    depth = 8 * image.dtype.itemsize
    data = zlib.compress(filtered_rows(image))
    path.write_bytes(
        SIGNATURE + ihdr(w, h, depth, COLOUR_TYPES[ch]) + chunk(b"IDAT", data) + chunk(b"IEND", b"")
    )
    return path


def write_png_bomb(path: Path, width: int, height: int, depth: int = 16) -> Path:
    """An RGB PNG whose header claims width × height, holding 64 rows of zeros."""
    rows = zlib.compress(bytes(64 * (1 + width * 3 * depth // 8)), 9)
    path.write_bytes(
        SIGNATURE + ihdr(width, height, depth, 2) + chunk(b"IDAT", rows) + chunk(b"IEND", b"")
    )
    return path
