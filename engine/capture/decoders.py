"""File decoders: one photo (or dataset file) to one frame on the wall grid.

These functions run inside the isolated decoder process
(:mod:`periscope.engine.capture.isolate`): they open untrusted files, so every size
is checked from the header before pixel data are decoded, and they return
only the small wall-grid result (:class:`Frame`), never the full image.

Formats:

* camera raw files, through rawpy (LibRaw): any 2 × 2 Bayer sensor. The
  mosaic is ``raw_image_visible``, the colour of each site comes from
  ``raw_colors_visible`` and ``color_desc``; the per-channel black level is
  subtracted (taken from the masked margins when LibRaw reports zeros and
  the margins are not black), sites at or above the white level (per channel
  when the camera records one) are saturated, the two greens are averaged
  (:mod:`periscope.engine.capture.cfa`);
* 16-bit (or 8-bit, or float) TIFF, linear and already demosaiced, through
  tifffile;
* PNG, linear and already demosaiced, 8- or 16-bit RGB or RGBA (alpha is
  dropped), through imagecodecs (libpng), which keeps all 16 bits (Pillow
  reduces 16-bit colour PNG to 8). Width, height, bit depth and colour type
  are read from the IHDR chunk and checked before anything is decompressed;
  greyscale and palette PNGs are refused, as greyscale TIFFs are (a capture
  needs three colour channels);
* the published dataset's MATLAB files (``image``, a raw Bayer mosaic in the
  layout ``[camera] cfa``; ``shutter_speed``; ``iterations`` or
  ``averaged_iterations``; optionally ``ground_truth``), through
  ``scipy.io.loadmat``; their exposure is shutter_speed × iterations, the
  factor the authors' loader normalizes by.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from periscope.engine.capture.cfa import bayer_planes, bayer_tile
from periscope.engine.capture.isolate import DecodeLimits, one_line, register_result_type
from periscope.engine.capture.rectify import Region, problem_in_image, resample
from periscope.engine.errors import InputError, LimitError

#: File name endings read as camera raw files by LibRaw.
RAW_SUFFIXES = frozenset(
    ".dng .cr2 .cr3 .crw .nef .nrw .arw .srf .sr2 .raf .orf .rw2 .rwl .pef .srw .3fr .iiq "
    ".erf .kdc .dcr .mos .mef .mrw .x3f .raw".split()
)
TIFF_SUFFIXES = frozenset({".tif", ".tiff"})
PNG_SUFFIXES = frozenset({".png"})
MAT_SUFFIXES = frozenset({".mat"})
NPZ_SUFFIXES = frozenset({".npz"})


@dataclass(frozen=True)
class DecodeRequest:
    """What the decoder process is asked to do with one file."""

    path: str
    region: Region
    grid: tuple[int, int]
    cfa: str = "RGGB"
    scene_shape: tuple[int, int] | None = None


@register_result_type
@dataclass
class Frame:
    """One decoded file on the wall grid.

    Attributes
    ----------
    name : str
        The file name.
    data : ndarray, (rows, cols, 3), float64
        Mean linear signal per wall cell, in the file's units above black
        (raw data numbers for raw files), *not* divided by the exposure.
    exposure_s : float or None
        The exposure the data integrate, seconds (for a dataset file:
        shutter_speed × iterations), when known.
    saturated_fraction : (r, g, b) or None
        Area fraction of the wall region whose sites are saturated.
    camera : dict
        make, model, and what identifies the sensor (size, CFA).
    info : dict
        Everything else worth reporting (levels, ISO, region, notes).
    ground_truth : ndarray or None
        The hidden scene, when the file carries one.
    channel_gains : (r, g, b) or None
        As-shot white balance relative to green.
    """

    name: str
    data: NDArray[np.float64]
    exposure_s: float | None
    saturated_fraction: tuple[float, float, float] | None
    camera: dict[str, Any]
    info: dict[str, Any] = field(default_factory=dict)
    ground_truth: NDArray[np.float64] | None = None
    channel_gains: tuple[float, float, float] | None = None


def decode_file(request: DecodeRequest, limits: DecodeLimits) -> Frame:
    """Decode one file by its name's ending (the isolated process's entry point)."""
    path = Path(request.path)
    name = path.name
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise InputError(f"{name}: cannot read ({exc.strerror})") from None
    if size == 0:
        raise InputError(f"{name}: the file is empty")
    suffix = path.suffix.lower()
    if suffix in RAW_SUFFIXES:
        return _decode_raw(path, request, limits)
    if suffix in TIFF_SUFFIXES:
        return _decode_tiff(path, request, limits)
    if suffix in PNG_SUFFIXES:
        return _decode_png(path, request, limits)
    if suffix in MAT_SUFFIXES:
        return _decode_mat(path, request, limits)
    if suffix in NPZ_SUFFIXES:
        return _decode_npz(path, request, limits)
    raise InputError(f"{name}: unsupported capture format '{suffix}'")


# ------------------------------------------------------------------ shared


def array_frame(
    a: NDArray,
    region: Region,
    grid: tuple[int, int],
    *,
    name: str,
    truth: NDArray | None = None,
    fmt: str = "npy",
) -> Frame:
    """Validate a (rows, cols, 3) array and bring it to the wall grid over ``region``."""
    rows, cols = grid
    if a.ndim != 3 or a.shape[2] != 3:
        raise InputError(f"{name}: expected shape (rows, cols, 3), got {a.shape}")
    if region.crop is None and region.corners is None and (a.shape[0] < rows or a.shape[1] < cols):
        raise InputError(
            f"{name}: {a.shape[0]}x{a.shape[1]} is smaller than the setup's wall grid {rows}x{cols}"
        )
    problem = problem_in_image(region, a.shape[:2], (rows, cols))
    if problem:
        raise InputError(f"{name}: {problem}")
    a64 = a.astype(np.float64)
    if not np.all(np.isfinite(a64)):
        raise InputError(f"{name}: contains NaN or infinite values")
    whole = region.corners is None and region.crop is None
    data = a64 if whole and a.shape[:2] == (rows, cols) else resample(a64, region, (rows, cols))
    camera = {"format": fmt, "make": None, "model": None, "sensor": [a.shape[1], a.shape[0]]}
    info = {
        "input_shape": list(a.shape),
        "dtype": str(a.dtype),
        "region": region.describe(a.shape[:2]),
    }
    gt = None if truth is None else np.asarray(truth, dtype=np.float64)
    return Frame(name, data, None, None, camera, info, ground_truth=gt)


def _decode_npz(path: Path, request: DecodeRequest, limits: DecodeLimits) -> Frame:
    """An ``.npz``: every member's header checked against the pixel limit, then read."""
    from periscope.engine.capture.npy import read_npz_checked

    arrays = read_npz_checked(
        path, names=("capture", "ground_truth"), max_pixels=limits.max_megapixels * 1e6
    )
    return array_frame(
        arrays["capture"],
        request.region,
        request.grid,
        name=path.name,
        truth=arrays.get("ground_truth"),
        fmt="npz",
    )


def _check_pixels(name: str, width: int, height: int, limits: DecodeLimits, what: str) -> None:
    mp = width * height / 1e6
    if width <= 0 or height <= 0:
        raise InputError(f"{name}: {what} claims an empty {width}x{height} image")
    if mp > limits.max_megapixels:
        raise LimitError(
            f"{name}: {what} claims {width}x{height} pixels ({mp:.0f} MP), over the "
            f"{limits.max_megapixels:g} MP limit"
        )


def _to_grid(
    name: str,
    planes: NDArray,
    saturated: NDArray | None,
    region: Region,
    grid: tuple[int, int],
    scale: float,
) -> tuple[NDArray[np.float64], tuple[float, float, float] | None, dict[str, Any]]:
    """Resample planes (and the saturation mask) over the region; region in sensor pixels."""
    in_planes = region.scaled(scale)
    problem = problem_in_image(in_planes, planes.shape[:2], grid)
    if problem:
        if scale != 1:
            problem += f" (colour planes: {scale:g} sensor pixels each)"
        raise InputError(f"{name}: {problem}")
    data = resample(planes, in_planes, grid)
    frac = None
    if saturated is not None:
        f = resample(saturated.astype(np.float32), in_planes, grid).mean(axis=(0, 1))
        frac = (float(f[0]), float(f[1]), float(f[2]))
    sensor_shape = (int(planes.shape[0] * scale), int(planes.shape[1] * scale))
    return data, frac, region.describe(sensor_shape)


def _tiff_tags(path: Path) -> dict[str, Any]:
    """Make, model, exposure and ISO from a TIFF-based file's first IFD and its EXIF IFD."""
    import tifffile

    out: dict[str, Any] = {}
    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages.first
            tags = page.tags
            for key in ("Make", "Model"):
                if key in tags:
                    out[key.lower()] = one_line(tags[key].value)
            exif = tags["ExifTag"].value if "ExifTag" in tags else {}
            exif = exif if isinstance(exif, dict) else {}
            for src in (exif, {t.name: t.value for t in tags.values()}):
                if "ExposureTime" in src and "exposure" not in out:
                    out["exposure"] = _rational(src["ExposureTime"])
                for key in ("ISOSpeedRatings", "PhotographicSensitivity"):
                    if key in src and "iso" not in out:
                        v = src[key]
                        out["iso"] = float(v[0] if isinstance(v, tuple | list) else v)
            out["header_size"] = (int(page.imagewidth), int(page.imagelength))
    except Exception:  # noqa: BLE001 - not TIFF-based (CR3, RAF, ...): no tags, LibRaw decides
        return out
    return out


def _unreadable(name: str, what: str, exc: Exception) -> InputError:
    return InputError(one_line(f"{name}: not a readable {what} ({type(exc).__name__}: {exc})"))


def _rational(value: Any) -> float | None:
    try:
        if isinstance(value, tuple | list):
            return float(value[0]) / float(value[1]) if float(value[1]) else None
        return float(value)
    except (TypeError, ValueError, IndexError):
        return None


# --------------------------------------------------------------------- raw


def _libraw_problem(exc: Exception) -> str:
    kind = type(exc).__name__
    first = exc.args[0] if exc.args else ""
    text = first.decode(errors="replace") if isinstance(first, bytes) else str(exc)
    if "Unsupported" in kind:
        return "not a raw file LibRaw can read (unsupported format or corrupt header)"
    if "IOError" in kind:
        return "truncated or unreadable raw file (LibRaw: input/output error)"
    if "TooBig" in kind or "Memory" in kind:
        return f"raw file too large to decode within the memory limit (LibRaw: {text})"
    return one_line(f"corrupt raw file (LibRaw {kind}: {text})")


def _decode_raw(path: Path, request: DecodeRequest, limits: DecodeLimits) -> Frame:
    import rawpy

    name = path.name
    tags = _tiff_tags(path)
    if "header_size" in tags:
        width, height = tags["header_size"]
        _check_pixels(name, width, height, limits, "the header")
    raw = rawpy.RawPy()
    try:
        try:
            raw.open_file(str(path))
        except rawpy.LibRawError as exc:
            raise InputError(f"{name}: {_libraw_problem(exc)}") from None
        sizes = raw.sizes
        _check_pixels(name, sizes.raw_width, sizes.raw_height, limits, "the sensor")
        try:
            raw.unpack()
        except rawpy.LibRawError as exc:
            raise InputError(f"{name}: {_libraw_problem(exc)}") from None
        if raw.raw_type != rawpy.RawType.Flat:
            raise InputError(
                f"{name}: unsupported sensor layout (three colours per site, e.g. Foveon or "
                "a reduced-size sRAW): periscope needs a Bayer mosaic"
            )
        desc = raw.color_desc.decode(errors="replace")
        colours = raw.raw_colors_visible
        mosaic = np.array(raw.raw_image_visible, dtype=np.uint16, copy=True)
        if mosaic.ndim != 2 or mosaic.shape[0] < 2 or mosaic.shape[1] < 2:
            raise InputError(f"{name}: unsupported sensor layout (no 2-D mosaic)")
        idx = np.array(colours[:2, :2], dtype=np.int64)
        letters = "".join(desc[k] if k < len(desc) else "?" for k in idx.ravel())
        tile = bayer_tile(letters)
        h, w = (mosaic.shape[0] // 2) * 2, (mosaic.shape[1] // 2) * 2
        periodic = np.array_equal(colours[:h, :w], np.tile(idx, (h // 2, w // 2)))
        if tile is None or not periodic:
            raise InputError(
                f"{name}: unsupported sensor layout (colour filter '{desc}' is not a 2x2 "
                "Bayer tile, e.g. X-Trans): periscope needs a Bayer mosaic"
            )
        black_ch = [float(b) for b in raw.black_level_per_channel]
        black_source = "metadata"
        margins = _masked_margin_black(raw, sizes)
        if margins is not None and not any(black_ch) and any(v > 0 for v in margins):
            black_ch, black_source = margins, "masked margins (metadata reports 0)"
        cam_white = raw.camera_white_level_per_channel
        if cam_white is not None and all(v > 0 for v in cam_white):
            white_ch = [float(v) for v in cam_white]
            white_source = "camera, per channel"
        else:
            white_ch = [float(raw.white_level)] * 4
            white_source = "white_level"
        black_pos = [black_ch[k] for k in idx.ravel()]
        white_pos = [white_ch[k] for k in idx.ravel()]
        other = raw.other
        exposure = float(other.shutter_speed) if other.shutter_speed > 0 else tags.get("exposure")
        iso = float(other.iso_speed) if other.iso_speed > 0 else tags.get("iso")
        wb = [float(v) for v in raw.camera_whitebalance]
        flip = int(sizes.flip)
    finally:
        raw.close()
    planes, saturated = bayer_planes(mosaic, tile, black=black_pos, white=white_pos)
    del mosaic
    data, frac, region = _to_grid(name, planes, saturated, request.region, request.grid, 2.0)
    gains = None
    if len(wb) >= 3 and wb[1] > 0 and wb[0] > 0 and wb[2] > 0:
        gains = (wb[0] / wb[1], 1.0, wb[2] / wb[1])
    rgb = {"R": tile.index("R"), "B": tile.index("B")}
    greens = [k for k, ch in enumerate(tile) if ch == "G"]
    camera = {
        "make": tags.get("make"),
        "model": tags.get("model"),
        "sensor": [int(sizes.raw_width), int(sizes.raw_height)],
        "visible": [int(sizes.width), int(sizes.height)],
        "cfa": tile,
        "format": "raw",
    }
    info = {
        "cfa": tile,
        "colour_desc": desc,
        "black_level": {
            "R": black_pos[rgb["R"]],
            "G": [black_pos[greens[0]], black_pos[greens[1]]],
            "B": black_pos[rgb["B"]],
            "source": black_source,
        },
        "white_level": {
            "R": white_pos[rgb["R"]],
            "G": [white_pos[greens[0]], white_pos[greens[1]]],
            "B": white_pos[rgb["B"]],
            "source": white_source,
        },
        "exposure_s": exposure,
        "iso": iso,
        "orientation_flip": flip,
        "region": region,
    }
    if exposure is not None and not (math.isfinite(exposure) and exposure > 0):
        exposure = None
    return Frame(name, data, exposure, frac, camera, info, channel_gains=gains)


def _masked_margin_black(raw: Any, sizes: Any) -> list[float] | None:
    """Median of the masked (non-visible) sensor margins per colour index, if any."""
    full_h, full_w = int(sizes.raw_height), int(sizes.raw_width)
    top, left = int(sizes.top_margin), int(sizes.left_margin)
    vis_h, vis_w = int(sizes.height), int(sizes.width)
    if (full_h, full_w) == (vis_h, vis_w):
        return None
    image = raw.raw_image
    colours = raw.raw_colors
    if image.ndim != 2 or image.shape != colours.shape:
        return None
    mask = np.ones(image.shape, dtype=bool)
    mask[top : top + vis_h, left : left + vis_w] = False
    if not mask.any():
        return None
    out = []
    for k in range(4):
        sel = image[mask & (colours == k)]
        out.append(float(np.median(sel)) if sel.size else 0.0)
    return out


# -------------------------------------------------------------------- TIFF


def _colour_image(name: str, a: NDArray, what: str) -> NDArray:
    if a.ndim == 3 and a.shape[2] in (3, 4):
        return a[:, :, :3]
    raise InputError(f"{name}: expected a colour {what} (rows, cols, 3), got shape {a.shape}")


def _decode_tiff(path: Path, request: DecodeRequest, limits: DecodeLimits) -> Frame:
    import tifffile

    name = path.name
    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages.first
            _check_pixels(name, int(page.imagewidth), int(page.imagelength), limits, "the header")
            shape, axes, dtype = tuple(page.shape), page.axes, np.dtype(page.dtype)
            if dtype.kind not in "uif":
                raise InputError(f"{name}: unsupported TIFF sample type {dtype}")
            if int(np.prod(shape)) * dtype.itemsize > limits.memory_bytes // 4:
                raise InputError(f"{name}: the image ({shape}, {dtype}) is too large to decode")
            a = page.asarray()
    except InputError:
        raise
    except MemoryError:
        raise
    except Exception as exc:  # noqa: BLE001 - tifffile raises many kinds on corrupt files
        raise _unreadable(name, "TIFF", exc) from None
    if axes.startswith("S") and a.ndim == 3 and a.shape[0] in (3, 4):
        a = np.moveaxis(a, 0, 2)
    a = _colour_image(name, a, "TIFF")
    data, _, region = _to_grid(name, a, None, request.region, request.grid, 1.0)
    camera = {"make": None, "model": None, "sensor": [a.shape[1], a.shape[0]], "format": "tiff"}
    info = {"dtype": str(dtype), "region": region, "note": "linear, demosaiced input assumed"}
    return Frame(name, data, None, _clipped_fraction(a, dtype, request), camera, info)


def _clipped_fraction(
    a: NDArray, dtype: np.dtype, request: DecodeRequest
) -> tuple[float, float, float] | None:
    """Fraction of the region at the integer type's maximum (its saturation)."""
    if dtype.kind != "u":
        return None
    top = np.iinfo(dtype).max
    mask = (a >= top).astype(np.float32)
    f = resample(mask, request.region, request.grid).mean(axis=(0, 1))
    return (float(f[0]), float(f[1]), float(f[2]))


# --------------------------------------------------------------------- PNG

#: PNG colour types (IHDR byte 25) and their channels.
_PNG_COLOUR_TYPES = {0: "greyscale", 2: "RGB", 3: "palette", 4: "greyscale + alpha", 6: "RGBA"}


def _png_header(name: str, path: Path) -> tuple[int, int, int, int]:
    """Width, height, bit depth and colour type from the IHDR chunk (the first, 13 bytes)."""
    with path.open("rb") as fh:
        head = fh.read(33)
    if len(head) < 33 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[8:16] != b"\0\0\0\x0dIHDR":
        raise InputError(f"{name}: not a PNG file")
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    return width, height, head[24], head[25]


def _decode_png(path: Path, request: DecodeRequest, limits: DecodeLimits) -> Frame:
    import imagecodecs

    name = path.name
    width, height, depth, colour_type = _png_header(name, path)
    _check_pixels(name, width, height, limits, "the header")
    if colour_type not in (2, 6):
        kind = _PNG_COLOUR_TYPES.get(colour_type, f"colour type {colour_type}")
        raise InputError(f"{name}: expected an RGB or RGBA PNG (rows, cols, 3), got {kind}")
    if depth not in (8, 16):
        raise InputError(f"{name}: invalid bit depth {depth} for an RGB PNG")
    dtype = np.dtype(np.uint8 if depth == 8 else np.uint16)
    channels = 3 if colour_type == 2 else 4
    decoded = width * height * channels * dtype.itemsize
    size = path.stat().st_size
    if decoded > limits.memory_bytes // 4 or size > limits.memory_bytes // 4:
        raise InputError(
            f"{name}: the image ({width}x{height}, {channels} x {depth} bits) is too large "
            "to decode"
        )
    try:
        a = imagecodecs.png_decode(path.read_bytes())
    except MemoryError:
        raise
    except Exception as exc:  # noqa: BLE001 - libpng reports corrupt files in many ways
        raise _unreadable(name, "PNG", exc) from None
    if a.shape != (height, width, channels) or a.dtype != dtype:
        raise InputError(
            f"{name}: decoded {a.shape} {a.dtype}, the header says "
            f"({height}, {width}, {channels}) {dtype}"
        )
    a = _colour_image(name, a, "PNG")
    data, _, region = _to_grid(name, a, None, request.region, request.grid, 1.0)
    camera = {"make": None, "model": None, "sensor": [width, height], "format": "png"}
    info = {"dtype": str(dtype), "region": region, "note": f"{depth}-bit PNG taken as linear"}
    return Frame(name, data, None, _clipped_fraction(a, dtype, request), camera, info)


# ------------------------------------------------------------------ MATLAB


def _scalar(name: str, contents: dict[str, Any], key: str) -> float:
    value = np.asarray(contents[key])
    if value.size != 1 or value.dtype.kind not in "uif":
        raise InputError(f"{name}: field '{key}' must be one number, got shape {value.shape}")
    v = float(value.ravel()[0])
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"{name}: field '{key}' must be positive, got {v}")
    return v


def _decode_mat(path: Path, request: DecodeRequest, limits: DecodeLimits) -> Frame:
    import scipy.io

    name = path.name
    with path.open("rb") as fh:
        header = fh.read(128)
    if header.startswith(b"MATLAB 7.3"):
        raise InputError(f"{name}: MATLAB v7.3 (HDF5) files are not supported; save with -v7")
    try:
        listing = {n: (shape, cls) for n, shape, cls in scipy.io.whosmat(str(path))}
    except Exception as exc:  # noqa: BLE001 - scipy raises many kinds on corrupt files
        raise _unreadable(name, "MATLAB file", exc) from None
    if "image" not in listing:
        raise InputError(f"{name}: no 'image' field (the raw Bayer mosaic)")
    shape = listing["image"][0]
    if len(shape) != 2:
        raise InputError(f"{name}: 'image' must be a 2-D Bayer mosaic, got shape {shape}")
    _check_pixels(name, int(shape[1]), int(shape[0]), limits, "'image'")
    for key, (shp, _) in listing.items():
        if int(np.prod(shp, dtype=np.int64)) > 4 * limits.max_megapixels * 1e6:
            raise InputError(f"{name}: field '{key}' of shape {shp} is too large")
    fields = ("image", "ground_truth", "shutter_speed", "iterations", "averaged_iterations")
    wanted = [k for k in fields if k in listing]
    try:
        contents = scipy.io.loadmat(str(path), variable_names=wanted)
    except MemoryError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise _unreadable(name, "MATLAB file", exc) from None
    image = np.asarray(contents["image"])
    if image.dtype.kind not in "uif":
        raise InputError(f"{name}: 'image' must be numeric, got {image.dtype}")
    if "shutter_speed" not in contents:
        raise InputError(f"{name}: no 'shutter_speed' field")
    shutter = _scalar(name, contents, "shutter_speed")
    count_key = "averaged_iterations" if "averaged_iterations" in contents else "iterations"
    iterations = _scalar(name, contents, count_key) if count_key in contents else 1.0
    tile = request.cfa
    planes, _ = bayer_planes(image, tile)
    data, _, region = _to_grid(name, planes, None, request.region, request.grid, 2.0)
    truth = None
    notes = []
    if "ground_truth" in contents:
        truth, note = _ground_truth(np.asarray(contents["ground_truth"]), request.scene_shape)
        if note:
            notes.append(note)
    sensor = [int(shape[1]), int(shape[0])]
    camera = {"make": None, "model": None, "sensor": sensor, "cfa": tile, "format": "mat"}
    info = {
        "cfa": tile,
        "cfa_source": "[camera] cfa (MATLAB files record none)",
        "shutter_speed": shutter,
        count_key: iterations,
        "exposure_s": shutter * iterations,
        "black_level": 0.0,
        "region": region,
        "notes": notes,
    }
    return Frame(name, data, shutter * iterations, None, camera, info, ground_truth=truth)


def _ground_truth(
    truth: NDArray, scene_shape: tuple[int, int] | None
) -> tuple[NDArray[np.float64] | None, str]:
    """The dataset's ground truth as a scene image at the setup's scene grid, if it fits."""
    from periscope.engine.arrays import resize_area

    if truth.ndim == 2:
        truth = np.repeat(truth[:, :, None], 3, axis=2)
    if truth.ndim != 3 or truth.shape[2] < 3 or truth.dtype.kind not in "uif":
        return None, f"ground_truth of shape {truth.shape} ignored (expected rows x cols x 3)"
    t = truth[:, :, :3].astype(np.float64)
    if scene_shape is None or t.shape[:2] == tuple(scene_shape):
        return t, ""
    if t.shape[0] < scene_shape[0] or t.shape[1] < scene_shape[1]:
        return None, f"ground_truth {t.shape[:2]} is smaller than the scene grid; ignored"
    note = f"ground_truth {t.shape[:2]} area-averaged to the scene grid"
    return resize_area(t, scene_shape), note
