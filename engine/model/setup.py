"""Experiment setups: the validated geometry of one periscopy experiment.

A setup is read from a TOML file (or a built-in preset) by :func:`load_setup`.
Units are metres. The frame: the hidden scene plane is y = 0 (facing +y), the
visible wall is y = D (facing −y), x is horizontal and z is up.

Grid conventions (fixed, public):

* Pixel and patch centres sit at the centres of the cells of the given
  ranges.
* Measurement image: row 0 is the top of the wall region (largest z), column
  0 its smallest x.
* Scene image: row 0 is its top (largest z), column 0 its *largest* x (as
  seen by a person at the wall looking at the hidden scene).
* Rows of A are measurement pixels in row-major order of the measurement
  image; columns of A are scene pixels in row-major order of the scene image.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from periscope.engine.errors import InputError, SetupError
from periscope.engine.model.geometry import MeshLimits, Occluder, OccluderPart, load_obj
from periscope.engine.model.grids import (
    CFA_PATTERNS,
    FALLOFF_AXES,
    Camera,
    Emitter,
    SceneGrid,
    SearchBox,
    WallGrid,
)
from periscope.engine.model.quadrilateral import quadrilateral_problem

FloatArray = NDArray[np.float64]
Range = tuple[float, float]


@dataclass(frozen=True)
class Setup:
    """A validated experiment geometry (see module docstring for the frame)."""

    scene: SceneGrid
    wall: WallGrid
    emitter: Emitter
    occluder: Occluder
    search: SearchBox
    name: str = "setup"
    camera: Camera = dataclasses.field(default_factory=Camera)

    def with_wall_shape(self, shape: tuple[int, int]) -> Setup:
        """The same setup measured on a different wall grid."""
        return dataclasses.replace(
            self, wall=dataclasses.replace(self.wall, shape=(int(shape[0]), int(shape[1])))
        )

    def with_scene_shape(self, shape: tuple[int, int]) -> Setup:
        """The same setup reconstructed on a different scene grid."""
        return dataclasses.replace(
            self, scene=dataclasses.replace(self.scene, shape=(int(shape[0]), int(shape[1])))
        )

    def with_subsamples(self, subsamples: int) -> Setup:
        """The same setup integrated with ``subsamples`` samples per patch axis."""
        return dataclasses.replace(
            self, scene=dataclasses.replace(self.scene, subsamples=int(subsamples))
        )

    def with_scene_margin(self, rows: int, cols: int) -> Setup:
        """The same setup with its scene window widened by ``rows`` patches above and
        below and ``cols`` patches left and right (the patches unchanged; the
        widened window has no margin of its own)."""
        sc = self.scene
        w, h = sc.patch_width, sc.patch_height
        scene = dataclasses.replace(
            sc,
            x_range=(sc.x_range[0] - cols * w, sc.x_range[1] + cols * w),
            z_range=(sc.z_range[0] - rows * h, sc.z_range[1] + rows * h),
            shape=(sc.shape[0] + 2 * int(rows), sc.shape[1] + 2 * int(cols)),
            margin=0.0,
            fit_margin=False,
        )
        return dataclasses.replace(self, scene=scene)

    def with_occluder_position(self, position: tuple[float, float, float]) -> Setup:
        """The same setup with the occluder's anchor at ``position``."""
        check_occluder_position(self, position)
        occ = dataclasses.replace(
            self.occluder, position=(float(position[0]), float(position[1]), float(position[2]))
        )
        return dataclasses.replace(self, occluder=occ)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-friendly summary (for result files)."""
        return {
            "name": self.name,
            "scene": {
                "x_range": list(self.scene.x_range),
                "z_range": list(self.scene.z_range),
                "shape": list(self.scene.shape),
                "subsamples": self.scene.subsamples,
                "margin": self.scene.margin,
                "fit_margin": self.scene.fit_margin,
            },
            "wall": {
                "distance": self.wall.distance,
                "x_range": list(self.wall.x_range),
                "z_range": list(self.wall.z_range),
                "shape": list(self.wall.shape),
            },
            "emitter": dataclasses.asdict(self.emitter),
            "occluder": {
                "parts": [
                    {
                        "shape": p.kind,
                        "size": list(p.size),
                        "offset": list(p.offset),
                        "stand_width": p.stand_width,
                        "triangles": int(p.local_triangles.shape[0]),
                    }
                    for p in self.occluder.parts
                ],
                "position": None
                if self.occluder.position is None
                else list(self.occluder.position),
            },
            "search": {
                "x": list(self.search.x),
                "y": list(self.search.y),
                "z": list(self.search.z),
            },
            "camera": {
                "corners": None
                if self.camera.corners is None
                else [list(c) for c in self.camera.corners],
                "crop": None if self.camera.crop is None else list(self.camera.crop),
                "cfa": self.camera.cfa,
                "burst_tolerance": self.camera.burst_tolerance,
            },
        }


# ---------------------------------------------------------------- validation

_ALLOWED = {
    "": {"scene", "wall", "emitter", "occluder", "search", "camera", "name"},
    "scene": {"x_range", "z_range", "shape", "subsamples", "margin", "fit_margin"},
    "wall": {"distance", "x_range", "z_range", "shape"},
    "emitter": {"falloff_vertical", "falloff_horizontal", "matlab_vertical_axis", "fit_falloff"},
    "occluder": {"shape", "size", "stand_width", "mesh", "position", "offset", "part"},
    "occluder.part": {"shape", "size", "stand_width", "mesh", "offset"},
    "search": {"x", "y", "z"},
    "camera": {"corners", "crop", "cfa", "burst_tolerance"},
}


class _Reader:
    """Reads typed values from one TOML table, naming the key in every error."""

    def __init__(self, table: Any, where: str, origin: str) -> None:
        if not isinstance(table, dict):
            raise SetupError(f"{origin}: [{where}] must be a table")
        self.table, self.where, self.origin = table, where, origin
        allowed = _ALLOWED[where.split("[")[0]]
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise SetupError(f"{origin}: [{where}] unknown key '{unknown[0]}'")

    def fail(self, key: str, problem: str) -> SetupError:
        return SetupError(f"{self.origin}: [{self.where}] {key}: {problem}")

    def get(self, key: str, default: Any = ...) -> Any:
        if key not in self.table:
            if default is ...:
                raise self.fail(key, "missing")
            return default
        return self.table[key]

    def number(self, key: str, default: Any = ..., *, positive: bool = False) -> float:
        value = self.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(key, f"expected a number, got {value!r}")
        if not np.isfinite(value):
            raise self.fail(key, "must be finite")
        if positive and value <= 0:
            raise self.fail(key, f"must be positive, got {value}")
        return float(value)

    def numbers(self, key: str, n: int, default: Any = ..., *, positive: bool = False):
        value = self.get(key, default)
        if (
            not isinstance(value, list)
            or len(value) != n
            or any(isinstance(v, bool) or not isinstance(v, int | float) for v in value)
        ):
            raise self.fail(key, f"expected {n} numbers, got {value!r}")
        if not all(np.isfinite(value)):
            raise self.fail(key, "must be finite")
        if positive and any(v <= 0 for v in value):
            raise self.fail(key, f"must be positive, got {value}")
        return tuple(float(v) for v in value)

    def range(self, key: str, default: Any = ...) -> Range:
        lo, hi = self.numbers(key, 2, default)
        if not lo < hi:
            raise self.fail(key, f"range is reversed or empty: [{lo}, {hi}]")
        return (lo, hi)

    def shape(self, key: str) -> tuple[int, int]:
        value = self.get(key)
        if (
            not isinstance(value, list)
            or len(value) != 2
            or any(isinstance(v, bool) or not isinstance(v, int) for v in value)
        ):
            raise self.fail(key, f"expected [rows, cols] as two integers, got {value!r}")
        if any(v <= 0 for v in value):
            raise self.fail(key, f"rows and cols must be positive, got {value}")
        if any(v > 4096 for v in value):
            raise self.fail(key, f"at most 4096 per axis, got {value}")
        return (int(value[0]), int(value[1]))

    def integer(self, key: str, default: Any = ..., *, lo: int = 1, hi: int = 64) -> int:
        value = self.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"expected an integer, got {value!r}")
        if not lo <= value <= hi:
            raise self.fail(key, f"must be between {lo} and {hi}, got {value}")
        return int(value)


def _read_part(
    r: _Reader, base_dir: Path | None, mesh_limits: MeshLimits | None = None
) -> OccluderPart:
    kinds = ("plate", "box")
    mesh = r.get("mesh", None)
    offset = r.numbers("offset", 3, [0.0, 0.0, 0.0])
    if mesh is not None:
        if "shape" in r.table or "size" in r.table:
            raise r.fail("mesh", "give either mesh or shape/size, not both")
        if not isinstance(mesh, str) or not mesh:
            raise r.fail("mesh", "expected the path of an OBJ file")
        if base_dir is None:
            raise r.fail("mesh", "a preset or in-memory setup cannot refer to a mesh file")
        path = Path(mesh)
        path = path if path.is_absolute() else base_dir / path
        if not path.is_file():
            raise r.fail("mesh", f"file not found: {mesh}")
        tris = load_obj(path, limits=mesh_limits)
        stand = r.number("stand_width", 0.0)
        if stand < 0:
            raise r.fail("stand_width", f"must be 0 or positive, got {stand}")
        return OccluderPart.mesh(tris, stand_width=stand, offset=offset)
    shape = r.get("shape")
    if shape not in kinds:
        raise r.fail("shape", f"expected one of {', '.join(kinds)} (or a mesh), got {shape!r}")
    stand = r.number("stand_width", 0.0)
    if stand < 0:
        raise r.fail("stand_width", f"must be 0 or positive, got {stand}")
    if shape == "plate":
        w, h = r.numbers("size", 2, positive=True)
        return OccluderPart.plate(w, h, stand_width=stand, offset=offset)
    size = r.numbers("size", 3, positive=True)
    return OccluderPart.box((size[0], size[1], size[2]), stand_width=stand, offset=offset)


def _read_camera(r: _Reader) -> Camera:
    corners = None
    if "corners" in r.table:
        value = r.get("corners")
        if (
            not isinstance(value, list)
            or len(value) != 4
            or any(
                not isinstance(p, list)
                or len(p) != 2
                or any(isinstance(v, bool) or not isinstance(v, int | float) for v in p)
                for p in value
            )
        ):
            raise r.fail("corners", f"expected four [u, v] pixel positions, got {value!r}")
        problem = quadrilateral_problem(value)
        if problem:
            raise r.fail("corners", problem)
        corners = tuple((float(u), float(v)) for u, v in value)
    crop = None
    if "crop" in r.table:
        if corners is not None:
            raise r.fail("crop", "give either corners or crop, not both")
        u0, v0, u1, v1 = r.numbers("crop", 4)
        if not (u0 < u1 and v0 < v1):
            got = r.get("crop")
            raise r.fail("crop", f"expected [u0, v0, u1, v1] with u0 < u1 and v0 < v1, got {got}")
        if u0 < 0 or v0 < 0:
            raise r.fail("crop", f"pixel positions must not be negative, got {r.get('crop')}")
        crop = (u0, v0, u1, v1)
    cfa = r.get("cfa", "RGGB")
    if not isinstance(cfa, str) or cfa.upper() not in CFA_PATTERNS:
        raise r.fail("cfa", f"expected one of {', '.join(CFA_PATTERNS)}, got {cfa!r}")
    tol = r.number("burst_tolerance", 0.1, positive=True)
    return Camera(corners=corners, crop=crop, cfa=cfa.upper(), burst_tolerance=tol)


def check_occluder_position(setup: Setup, position) -> None:
    """Raise :class:`SetupError` unless the occluder at ``position`` lies between the planes."""
    pos = np.asarray(position, dtype=np.float64)
    if pos.shape != (3,) or not np.all(np.isfinite(pos)):
        raise SetupError(f"occluder position must be three finite numbers x,y,z, got {position}")
    tris = setup.occluder.triangles(pos)
    y = tris[..., 1]
    d = setup.wall.distance
    if y.min() <= 0.0 or y.max() >= d:
        raise SetupError(
            f"occluder at {tuple(round(float(p), 4) for p in pos)} spans y = "
            f"[{y.min():.4f}, {y.max():.4f}] m, outside the space between the scene "
            f"(y = 0) and the wall (y = {d})"
        )


def parse_setup(
    data: dict[str, Any],
    *,
    origin: str,
    base_dir: Path | None,
    mesh_limits: MeshLimits | None = None,
) -> Setup:
    """Validate a parsed TOML document and build a :class:`Setup`.

    Parameters
    ----------
    data : dict
        The parsed TOML.
    origin : str
        The file's name, for messages.
    base_dir : Path or None
        Where ``mesh`` paths are relative to (None: meshes are refused).
    mesh_limits : MeshLimits, optional
        Limits of the mesh files (none when omitted).

    Raises
    ------
    LimitError
        A mesh over ``mesh_limits``.
    SetupError
        One line naming the key and the problem; also for anything
        unexpected a crafted document provokes (it names the file).
    """
    try:
        return _parse_setup(data, origin=origin, base_dir=base_dir, mesh_limits=mesh_limits)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - whatever a crafted document provokes is its fault
        raise SetupError(f"{origin}: cannot be read as a setup ({type(exc).__name__})") from None


def _parse_setup(
    data: dict[str, Any], *, origin: str, base_dir: Path | None, mesh_limits: MeshLimits | None
) -> Setup:
    top = _Reader(data, "", origin)
    scene_r = _Reader(top.get("scene"), "scene", origin)
    scene = SceneGrid(
        x_range=scene_r.range("x_range"),
        z_range=scene_r.range("z_range"),
        shape=scene_r.shape("shape"),
        subsamples=scene_r.integer("subsamples", 8, lo=1, hi=32),
        margin=scene_r.number("margin", 0.0),
        fit_margin=scene_r.get("fit_margin", False),
    )
    if not 0.0 <= scene.margin <= 1.0:
        raise scene_r.fail("margin", f"must be between 0 and 1, got {scene.margin}")
    if not isinstance(scene.fit_margin, bool):
        raise scene_r.fail("fit_margin", f"must be true or false, got {scene.fit_margin!r}")
    wall_r = _Reader(top.get("wall"), "wall", origin)
    wall = WallGrid(
        distance=wall_r.number("distance", positive=True),
        x_range=wall_r.range("x_range"),
        z_range=wall_r.range("z_range"),
        shape=wall_r.shape("shape"),
    )
    em_r = _Reader(top.get("emitter", {}), "emitter", origin)
    compat = em_r.get("matlab_vertical_axis", False)
    if not isinstance(compat, bool):
        raise em_r.fail("matlab_vertical_axis", f"expected true or false, got {compat!r}")
    fit = em_r.get("fit_falloff", [])
    if (
        not isinstance(fit, list)
        or any(axis not in FALLOFF_AXES for axis in fit)
        or len(set(fit)) != len(fit)
    ):
        raise em_r.fail(
            "fit_falloff",
            f"expected a list of distinct axes among {', '.join(FALLOFF_AXES)}, got {fit!r}",
        )
    emitter = Emitter(
        falloff_vertical=em_r.number("falloff_vertical", 20.0),
        falloff_horizontal=em_r.number("falloff_horizontal", 1.0),
        matlab_vertical_axis=compat,
        fit_falloff=tuple(axis for axis in FALLOFF_AXES if axis in fit),
    )
    if emitter.falloff_vertical < 0 or emitter.falloff_horizontal < 0:
        raise em_r.fail("falloff_vertical", "fall-off exponents must be 0 or positive")

    occ_r = _Reader(top.get("occluder"), "occluder", origin)
    parts_data = occ_r.get("part", None)
    parts: list[OccluderPart] = []
    own = {k: v for k, v in occ_r.table.items() if k not in ("position", "part")}
    if own:
        own_r = _Reader(own, "occluder.part", origin)
        own_r.where = "occluder"
        parts.append(_read_part(own_r, base_dir, mesh_limits))
    if parts_data is not None:
        if not isinstance(parts_data, list) or not parts_data:
            raise occ_r.fail("part", "expected one or more [[occluder.part]] tables")
        for i, pd in enumerate(parts_data):
            part_r = _Reader(pd, f"occluder.part[{i}]", origin)
            parts.append(_read_part(part_r, base_dir, mesh_limits))
    if not parts:
        raise occ_r.fail("shape", "missing (give shape/size, mesh, or [[occluder.part]] tables)")
    position = occ_r.get("position", None)
    occluder = Occluder(tuple(parts))

    search_r = _Reader(top.get("search", {}), "search", origin)
    d = wall.distance
    search = SearchBox(
        x=search_r.range("x", [scene.x_range[0], wall.x_range[1]]),
        y=search_r.range("y", [0.1 * d, 0.9 * d]),
        z=search_r.range("z", [0.0, wall.z_range[1]]),
    )
    if search.y[0] <= 0 or search.y[1] >= d:
        raise search_r.fail("y", f"must lie strictly between 0 and the wall distance {d}")

    camera = _read_camera(_Reader(top.get("camera", {}), "camera", origin))

    name = top.get("name", origin)
    if not isinstance(name, str):
        raise top.fail("name", "expected a string")
    setup = Setup(scene, wall, emitter, occluder, search, name=name, camera=camera)
    if position is not None:
        pos = occ_r.numbers("position", 3)
        try:
            check_occluder_position(setup, pos)
        except SetupError as exc:
            raise occ_r.fail("position", str(exc)) from None
        setup = dataclasses.replace(setup, occluder=Occluder(tuple(parts), pos))
    return setup


# ------------------------------------------------------------------ loading


def list_presets() -> list[str]:
    """Names of the built-in setups."""
    folder = resources.files("periscope.engine.model.presets")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_setup(source: str | Path) -> Setup:
    """Load a setup from a TOML file path or a built-in preset name.

    Parameters
    ----------
    source : str or Path
        A preset name (see :func:`list_presets`) or the path of a TOML file.
        Mesh paths inside a file are relative to the file's folder.

    Raises
    ------
    SetupError
        For an unknown preset, an unreadable file, invalid TOML or any
        validation failure; the message is one line.
    """
    text_source = str(source)
    if text_source in list_presets() and not Path(text_source).exists():
        text = (
            resources.files("periscope.engine.model.presets") / f"{text_source}.toml"
        ).read_text()
        return parse_setup(parse_toml(text, text_source), origin=text_source, base_dir=None)
    path = Path(source)
    if not path.is_file():
        known = ", ".join(list_presets())
        raise SetupError(f"setup {text_source}: no such file or preset (presets: {known})")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SetupError(f"setup {path.name}: cannot read ({exc.__class__.__name__})") from None
    return parse_setup(parse_toml(text, path.name), origin=path.name, base_dir=path.parent)


def load_setup_text(
    text: str,
    *,
    origin: str = "setup",
    base_dir: Path | None = None,
    mesh_limits: MeshLimits | None = None,
) -> Setup:
    """Load a setup from TOML text (e.g. an uploaded file)."""
    data = parse_toml(text, origin)
    return parse_setup(data, origin=origin, base_dir=base_dir, mesh_limits=mesh_limits)


def parse_toml(text: str, origin: str) -> dict[str, Any]:
    """TOML text as a dict; any failure (nesting that exhausts the stack too) a SetupError.

    Raises
    ------
    SetupError
        One line naming ``origin``.
    """
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SetupError(f"{origin}: invalid TOML ({exc})") from None
    except RecursionError:
        raise SetupError(f"{origin}: invalid TOML (nested too deeply)") from None
    except Exception as exc:  # noqa: BLE001 - whatever a crafted file provokes is its fault
        raise SetupError(f"{origin}: invalid TOML ({type(exc).__name__})") from None
