"""What a job is made of: uploaded files under safe names, the setup, the options.

Uploaded file names never become paths. Captures are stored as
``capture-<i><suffix>`` (the suffix kept only when it is a short run of
letters and digits, since ingestion goes by it), the setup as
``setup.toml`` and meshes as ``mesh-<i>.obj``; the names the client gave are
kept for messages and reports only. A setup's ``mesh = "…"`` references are
matched by their final name component against the uploaded meshes and
rewritten to the stored names before the setup is parsed, so an uploaded
setup cannot make the server read any other file.

A job's *spec* (stored with its record) is JSON::

    {"captures": [{"file": "capture-0.npy", "name": "photo.npy"}, …],
     "setup": {"preset": "nature2019"}
              | {"file": "setup.toml", "name": "lab.toml", "meshes": {"chair.obj": "mesh-0.obj"}},
     "options": {"occluder": [x, y, z] | null, "ensemble": false, "lambda": null,
                 "difference_scale": null}}
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable
from pathlib import Path, PurePosixPath
from typing import Any

from periscope.engine.capture.measurement import Measurement
from periscope.engine.errors import InputError, SetupError
from periscope.engine.model.geometry import MeshLimits
from periscope.engine.model.setup import Setup, list_presets, load_setup, parse_setup, parse_toml
from periscope.engine.pipeline import JobOptions

_SUFFIX = re.compile(r"\.[A-Za-z0-9]{1,5}")
_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off", ""}


def display_name(filename: str | None, fallback: str) -> str:
    """The last component of a client's file name, printable and short, for messages."""
    base = PurePosixPath((filename or "").replace("\\", "/")).name
    base = "".join(ch for ch in base if ch.isprintable())[:100]
    return base if base not in ("", ".", "..") else fallback


def safe_suffix(filename: str | None) -> str:
    """The file name's extension, lowercased, if it is 1-5 letters or digits; else empty."""
    suffix = PurePosixPath((filename or "").replace("\\", "/")).suffix
    return suffix.lower() if _SUFFIX.fullmatch(suffix) else ""


def capture_file_name(index: int, filename: str | None) -> str:
    """The stored name of the ``index``-th capture file."""
    return f"capture-{index}{safe_suffix(filename)}"


def flat_field_file_name(index: int, filename: str | None) -> str:
    """The stored name of the ``index``-th flat-field file."""
    return f"flat-{index}{safe_suffix(filename)}"


def mesh_file_name(index: int) -> str:
    """The stored name of the ``index``-th mesh."""
    return f"mesh-{index}.obj"


# ------------------------------------------------------------------ options


def parse_options(
    *,
    occluder: str | None,
    ensemble: str | None,
    lam: str | None,
    difference_scale: str | None = None,
) -> dict[str, Any]:
    """The form's option fields as the spec's ``options``.

    Raises
    ------
    InputError
        A field that does not parse, one line naming it.
    """
    position: list[float] | None = None
    if occluder is not None and occluder.strip():
        try:
            values = [float(v) for v in occluder.split(",")]
        except ValueError:
            values = []
        if len(values) != 3 or not all(math.isfinite(v) for v in values):
            raise InputError(f"occluder: expected x,y,z in metres, got '{occluder[:60]}'")
        position = values
    flag = (ensemble or "").strip().lower()
    if flag not in _TRUE | _FALSE:
        raise InputError(f"ensemble: expected true or false, got '{flag[:20]}'")
    lam_value = _non_negative(lam, "lambda", "a non-negative number")
    scale = _non_negative(
        difference_scale, "difference_scale", "a non-negative number of wall rows"
    )
    return {
        "occluder": position,
        "ensemble": flag in _TRUE,
        "lambda": lam_value,
        "difference_scale": scale,
    }


def _non_negative(text: str | None, field: str, expected: str) -> float | None:
    """A form field holding a finite number ≥ 0, or None where it is absent or blank."""
    if text is None or not text.strip():
        return None
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not (math.isfinite(value) and value >= 0):
        raise InputError(f"{field}: expected {expected}, got '{text[:30]}'")
    return value


def job_options(spec: dict[str, Any]) -> JobOptions:
    """The pipeline's options for a spec (the same defaults as ``periscope run``)."""
    opts = spec["options"]
    occluder = opts.get("occluder")
    return JobOptions(
        localize=occluder is None,
        occluder=tuple(occluder) if occluder is not None else None,
        ensemble=bool(opts.get("ensemble")),
        lam=opts.get("lambda"),
        difference_scale=opts.get("difference_scale"),
    )


# -------------------------------------------------------------------- setup


def check_preset(name: str) -> str:
    """``name`` if it is a built-in preset, else :class:`SetupError`."""
    known = list_presets()
    if name not in known:
        raise SetupError(f"preset '{name[:60]}': unknown (presets: {', '.join(known)})")
    return name


def _mesh_refs(data: dict[str, Any]) -> list[dict[str, Any]]:
    """The tables of a parsed setup that may hold a ``mesh`` key."""
    occ = data.get("occluder")
    if not isinstance(occ, dict):
        return []
    tables = [occ]
    parts = occ.get("part")
    if isinstance(parts, list):
        tables += [p for p in parts if isinstance(p, dict)]
    return tables


def rewrite_meshes(data: dict[str, Any], meshes: dict[str, str], *, origin: str) -> None:
    """Point every ``mesh`` reference at its stored upload (in place)."""
    for table in _mesh_refs(data):
        ref = table.get("mesh")
        if not isinstance(ref, str):
            continue
        key = display_name(ref, ref)
        if key not in meshes:
            raise SetupError(
                f"{origin}: mesh '{ref[:80]}' was not uploaded (send it in the field 'meshes')"
            )
        table["mesh"] = meshes[key]


def load_job_setup(
    spec: dict[str, Any], inputs: Path, *, mesh_limits: MeshLimits | None = None
) -> Setup:
    """The job's setup: a preset, or the stored TOML with its meshes from ``inputs``.

    Raises
    ------
    LimitError
        A mesh over ``mesh_limits``.
    SetupError
        One line naming the problem (anything a crafted file provokes
        included: invalid or too deeply nested TOML, odd structures).
    """
    setup_spec = spec["setup"]
    if "preset" in setup_spec:
        return load_setup(check_preset(setup_spec["preset"]))
    origin = setup_spec.get("name", "setup.toml")
    try:
        text = (inputs / setup_spec["file"]).read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise SetupError(f"{origin}: not UTF-8 text") from None
    data = parse_toml(text, origin)
    try:
        rewrite_meshes(data, setup_spec.get("meshes", {}), origin=origin)
    except SetupError:
        raise
    except Exception as exc:  # noqa: BLE001 - whatever a crafted file provokes is its fault
        raise SetupError(f"{origin}: cannot be read as a setup ({type(exc).__name__})") from None
    return parse_setup(data, origin=origin, base_dir=inputs, mesh_limits=mesh_limits)


# ----------------------------------------------------------------- captures


def capture_paths(spec: dict[str, Any], inputs: Path) -> list[str | Path]:
    """The stored capture files, in upload order."""
    return [inputs / c["file"] for c in spec["captures"]]


def flat_field_paths(spec: dict[str, Any], inputs: Path) -> list[str | Path]:
    """The stored flat-field files, in upload order (none when the job has no flat field)."""
    return [inputs / c["file"] for c in spec.get("flat_field", [])]


def load_job_measurement(
    spec: dict[str, Any],
    inputs: Path,
    setup: Setup,
    *,
    limits: Any = None,
    stop: Callable[[], str | None] | None = None,
) -> Measurement:
    """The job's capture, divided by its flat field when it has one; InputError on bad files."""
    from periscope.engine.capture.flatfield import load_flat_corrected

    return load_flat_corrected(
        capture_paths(spec, inputs), flat_field_paths(spec, inputs), setup, limits=limits, stop=stop
    )


def _stored_names(spec: dict[str, Any]) -> dict[str, str]:
    """Stored file name → the client's name, for every upload of the spec."""
    names = {c["file"]: c["name"] for c in [*spec["captures"], *spec.get("flat_field", [])]}
    setup = spec.get("setup", {})
    names.update({stored: given for given, stored in setup.get("meshes", {}).items()})
    if "file" in setup:
        names[setup["file"]] = setup.get("name", setup["file"])
    return names


def user_names(text: str, spec: dict[str, Any]) -> str:
    """``text`` with stored file names replaced by the names the client gave.

    One pass, longest stored name first, so that ``capture-1`` never eats the
    start of ``capture-10`` and a client's name is never replaced again.
    """
    names = _stored_names(spec)
    if not names:
        return text
    stored = sorted(names, key=len, reverse=True)
    pattern = re.compile(r"(?<![\w-])(?:" + "|".join(re.escape(f) for f in stored) + r")(?![\w-])")
    return pattern.sub(lambda m: names[m.group(0)], text)


#: The folders of an absolute path (what is dropped from messages).
_FOLDERS = re.compile(r"(?<![\w.~-])/(?:[^\s/'\"]+/)+")


def public_text(text: str, spec: dict[str, Any]) -> str:
    """A message fit for the client: no server paths, the uploads by the client's names.

    Every absolute path is cut to its last component, then stored names are
    replaced by the client's (:func:`user_names`).
    """
    return user_names(_FOLDERS.sub("", text), spec)


def _renamed(value: Any, spec: dict[str, Any]) -> Any:
    if isinstance(value, str):
        return user_names(value, spec)
    if isinstance(value, dict):
        return {k: _renamed(v, spec) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_renamed(v, spec) for v in value)
    return value


def with_user_names(measurement: Measurement, spec: dict[str, Any]) -> Measurement:
    """The measurement with the files named as the client named them.

    Its sources and every text of its ingestion metadata (a burst's frame
    list, rejected frames, warnings), so that ``result.json`` reads as
    ``periscope run`` writes it for files of those names.
    """
    sources = [user_names(str(s), spec) for s in measurement.sources]
    metadata = _renamed(measurement.metadata, spec)
    return dataclasses.replace(measurement, sources=sources, metadata=metadata)
