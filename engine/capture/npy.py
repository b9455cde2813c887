"""Reading ``.npy`` and ``.npz`` files from untrusted sources: header first, no pickles.

An ``.npz`` is a zip of ``.npy`` members, each possibly deflated a
thousandfold (a decompression bomb). :func:`npz_headers` therefore reads
only the zip directory and the ``.npy`` header at the start of every member
(a few kilobytes of each member are inflated, never the member);
:func:`check_array_pixels` holds each declared shape against a pixel limit,
and :func:`read_npz_checked` reads an array only after every member passed.
"""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import IO

import numpy as np
from numpy.typing import NDArray
from periscope.engine.errors import InputError, LimitError

#: Largest array accepted, in elements.
MAX_ELEMENTS = 200_000_000
#: Most members of an ``.npz``.
MAX_MEMBERS = 64
#: Room for the ``.npy`` header in a member's declared size, bytes.
HEADER_ROOM = 1 << 16


def _check_header(fh: IO[bytes], name: str) -> tuple[tuple[int, ...], np.dtype]:
    """Read and vet an ``.npy`` header (version, dtype, size) without reading the data."""
    try:
        major, minor = np.lib.format.read_magic(fh)
        if (major, minor) == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
        elif major in (2, 3):
            shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise ValueError(f"unsupported .npy version {major}.{minor}")
    except (ValueError, OSError, SyntaxError, EOFError) as exc:
        raise InputError(f"{name}: not a valid .npy file ({exc})") from None
    if dtype.hasobject:
        raise InputError(
            f"{name}: holds a pickled object array (dtype object); pickles are refused"
        )
    if dtype.kind not in "uif":
        raise InputError(f"{name}: expected a real numeric array, got dtype {dtype}")
    if int(np.prod(shape, dtype=np.int64)) > MAX_ELEMENTS:
        raise InputError(f"{name}: array of shape {shape} is too large")
    return shape, dtype


def array_pixels(shape: Sequence[int]) -> int:
    """Pixels an array of ``shape`` counts for: its elements, over 3 for a colour image.

    (rows, cols) and (rows, cols, 3) both count rows × cols; any array of
    three or more axes counts a third of its elements, so that no shape
    holds more than three values per counted pixel.
    """
    elements = int(np.prod([int(n) for n in shape], dtype=np.int64))
    return elements if len(shape) < 3 else -(-elements // 3)


def check_array_pixels(shape: Sequence[int], name: str, max_pixels: float | None) -> None:
    """:class:`LimitError` when an array of ``shape`` counts more than ``max_pixels``."""
    if max_pixels is None:
        return
    pixels = array_pixels(shape)
    if pixels > max_pixels:
        dims = "x".join(str(int(n)) for n in shape)
        raise LimitError(
            f"{name}: array of shape {dims} is {pixels} pixels, more than the limit of "
            f"{int(max_pixels)}",
            limit="pixels",
        )


def npz_headers(
    path: Path, *, name: str | None = None, max_pixels: float | None = None
) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Every ``.npy`` member of an ``.npz``: member name (without ``.npy``) → (shape, dtype).

    Only the zip directory and each member's ``.npy`` header are read. Each
    member's declared shape is checked (dtype, size, and against
    ``max_pixels``), and its declared uncompressed size must not exceed what
    the shape needs, before the next member is looked at.

    Raises
    ------
    LimitError
        A member over ``max_pixels``.
    InputError
        Not a zip of valid ``.npy`` members.
    """
    label = name or path.name
    out: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            infos = [i for i in zf.infolist() if i.filename.endswith(".npy")]
            if len(zf.infolist()) > MAX_MEMBERS:
                raise InputError(f"{label}: more than {MAX_MEMBERS} members")
            for info in infos:
                key = info.filename[:-4]
                where = f"{label}[{key[:40]}]"
                with zf.open(info) as fh:
                    shape, dtype = _check_header(fh, where)
                check_array_pixels(shape, where, max_pixels)
                needed = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
                if info.file_size > needed + HEADER_ROOM:
                    raise InputError(
                        f"{where}: the member declares {info.file_size} bytes, more than its "
                        f"shape {shape} needs"
                    )
                out[key] = (shape, dtype)
    except InputError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError) as exc:
        raise InputError(f"{label}: not a valid .npz file ({type(exc).__name__})") from None
    except (ValueError, OSError, EOFError, KeyError, RuntimeError) as exc:
        raise InputError(f"{label}: not a valid .npz file ({type(exc).__name__})") from None
    return out


def read_npy_checked(path: Path) -> NDArray:
    """Load a ``.npy`` after checking its header (dtype, size); no pickles."""
    try:
        with path.open("rb") as fh:
            _check_header(fh, path.name)
    except OSError as exc:
        raise InputError(f"{path.name}: cannot read ({exc.strerror})") from None
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise InputError(f"{path.name}: cannot read array ({exc})") from None


def read_npz_checked(
    path: Path, *, names: Sequence[str], max_pixels: float | None = None
) -> dict[str, NDArray]:
    """Arrays of an ``.npz``, read only after every member's header passed; no pickles.

    The first of ``names`` is the main array: the member of that name, or the
    archive's only member. The other names are optional members. Every
    member (read or not) is checked by :func:`npz_headers`, against
    ``max_pixels`` too (a :class:`LimitError`).
    """
    headers = npz_headers(path, max_pixels=max_pixels)
    members = {key: key + ".npy" for key in headers}
    main = names[0]
    if main not in members:
        if len(members) != 1:
            raise InputError(
                f"{path.name}: expected one array or one named '{main}', "
                f"found {sorted(members) or 'none'}"
            )
        members = {main: next(iter(members.values()))}
    try:
        with zipfile.ZipFile(path) as zf:
            out = {}
            for key in names:
                if key not in members:
                    continue
                with zf.open(members[key]) as fh:
                    out[key] = np.lib.format.read_array(fh, allow_pickle=False)
            return out
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError, RuntimeError) as exc:
        raise InputError(f"{path.name}: not a valid .npz file ({type(exc).__name__})") from None
