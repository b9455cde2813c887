"""Reading ``.npy`` and ``.npz`` files from untrusted sources: header first, no pickles."""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import IO

import numpy as np
from numpy.typing import NDArray
from periscope.engine.errors import InputError

#: Largest array accepted, in elements.
MAX_ELEMENTS = 200_000_000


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


def read_npz_checked(path: Path, *, names: Sequence[str]) -> dict[str, NDArray]:
    """Arrays of an ``.npz``, each header checked before its data are read; no pickles.

    The first of ``names`` is the main array: the member of that name, or the
    archive's only member. The other names are optional members.
    """
    try:
        with zipfile.ZipFile(path) as zf:
            members = {m[:-4]: m for m in zf.namelist() if m.endswith(".npy")}
            main = names[0]
            if main not in members:
                if len(members) != 1:
                    raise InputError(
                        f"{path.name}: expected one array or one named '{main}', "
                        f"found {sorted(members) or 'none'}"
                    )
                members = {main: next(iter(members.values()))}
            out = {}
            for key in names:
                if key not in members:
                    continue
                with zf.open(members[key]) as fh:
                    _check_header(fh, f"{path.name}[{key}]")
                with zf.open(members[key]) as fh:
                    out[key] = np.lib.format.read_array(fh, allow_pickle=False)
            return out
    except InputError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        why = f"{type(exc).__name__}: {exc}"
        raise InputError(f"{path.name}: not a valid .npz file ({why})") from None
