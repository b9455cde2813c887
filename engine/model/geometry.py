"""Occluder geometry: plates, boxes and polygon meshes as triangles.

Every occluder part is a set of triangles given relative to the occluder's
*anchor* (metres, project frame: x horizontal, y distance from the scene
plane, z up). :meth:`OccluderPart.triangles` places a part at an absolute
anchor position and returns an array of shape ``(T, 3, 3)``:
``triangles[t, k]`` is vertex ``k`` (x, y, z) of triangle ``t``.

The flat plate is fronto-parallel (the plane y = anchor y); its anchor is the
plate's lower-left corner (smallest x, smallest z). A stand of width
``stand_width`` runs from the floor (z = 0) up to the lower edge of the part,
centred in x under it, in the part's middle y-plane; its height therefore
depends on the anchor's z, which is why parts are placed by a method rather
than translated.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from periscope.engine.errors import LimitError, SetupError
from periscope.engine.model.closed import closed_surface_orientation, drop_interior_faces
from periscope.engine.model.coplanar import merge_coplanar_triangles

FloatArray = NDArray[np.float64]


def _xyz(v: Sequence[float]) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def rectangle_xz(x0: float, x1: float, z0: float, z1: float, y: float) -> FloatArray:
    """Two triangles covering the fronto-parallel rectangle [x0, x1] × [z0, z1] at depth y."""
    corners = np.array([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]], dtype=np.float64)
    return corners[[[0, 1, 2], [0, 2, 3]]]


def box_triangles(size: tuple[float, float, float]) -> FloatArray:
    """Twelve triangles of the axis-aligned box [0, sx] × [0, sy] × [0, sz]."""
    sx, sy, sz = size
    v = np.array(
        [[x, y, z] for z in (0.0, sz) for y in (0.0, sy) for x in (0.0, sx)], dtype=np.float64
    )
    # vertex index = 4*iz + 2*iy + ix
    quads = [
        (0, 1, 5, 4),  # y = 0 face (towards the scene)
        (2, 3, 7, 6),  # y = sy face (towards the wall)
        (0, 2, 6, 4),  # x = 0
        (1, 3, 7, 5),  # x = sx
        (0, 1, 3, 2),  # z = 0
        (4, 5, 7, 6),  # z = sz
    ]
    tris = [(a, b, c) for a, b, c, d in quads] + [(a, c, d) for a, b, c, d in quads]
    return v[np.array(tris)]


@dataclass(frozen=True)
class MeshLimits:
    """Size limits of a mesh file, checked while it is read.

    Attributes
    ----------
    max_bytes : int
        Largest file, bytes (checked before it is read).
    max_triangles : int
        Most triangles after fan triangulation, counted per ``f`` record
        before its triangles are built; vertices may number at most three
        times this.
    """

    max_bytes: int = 50_000_000
    max_triangles: int = 1_000_000

    @property
    def max_vertices(self) -> int:
        """Most ``v`` records."""
        return 3 * self.max_triangles


def load_obj(path: Path, *, limits: MeshLimits | None = None) -> FloatArray:
    """Read a Wavefront OBJ file into triangles (polygons are fan-triangulated).

    Only ``v`` and ``f`` records are used (``f`` indices may be ``i``, ``i/t``,
    ``i/t/n`` or ``i//n``, negative indices count from the end); other records
    are ignored. Coordinates are metres relative to the occluder's anchor.

    Parameters
    ----------
    path : Path
    limits : MeshLimits, optional
        File size, vertex and triangle limits (none when omitted).

    Raises
    ------
    LimitError
        Over ``limits`` (``limit`` is ``"mesh_bytes"`` or ``"triangles"``),
        found before the file is read or while it is counted.
    SetupError
        When the file cannot be read, has a malformed record, an index out of
        range, or no faces.
    """
    if limits is not None:
        try:
            size = path.stat().st_size
        except OSError as exc:
            raise SetupError(f"mesh {path.name}: cannot read ({exc.__class__.__name__})") from None
        if size > limits.max_bytes:
            raise LimitError(
                f"mesh {path.name}: {size} bytes, more than the limit of {limits.max_bytes}",
                limit="mesh_bytes",
            )
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except (OSError, UnicodeDecodeError) as exc:
        raise SetupError(f"mesh {path.name}: cannot read ({exc.__class__.__name__})") from None
    max_vertices = limits.max_vertices if limits is not None else None
    max_triangles = limits.max_triangles if limits is not None else None
    vertices: list[tuple[float, float, float]] = []
    faces: list[list[int]] = []
    triangles = 0
    for lineno, raw in enumerate(text.splitlines(), start=1):
        parts = raw.split("#", 1)[0].split()
        if not parts:
            continue
        if parts[0] == "v":
            if max_vertices is not None and len(vertices) >= max_vertices:
                raise LimitError(
                    f"mesh {path.name}: line {lineno}: more than {max_vertices} vertices "
                    f"(three times the limit of {max_triangles} triangles)",
                    limit="triangles",
                )
            try:
                xyz = tuple(float(p) for p in parts[1:4])
            except ValueError:
                xyz = ()
            if len(xyz) != 3 or not all(np.isfinite(xyz)):
                raise SetupError(f"mesh {path.name}: line {lineno}: malformed vertex")
            vertices.append((xyz[0], xyz[1], xyz[2]))
        elif parts[0] == "f":
            triangles += max(len(parts) - 3, 0)  # a fan of n vertices is n - 2 triangles
            if max_triangles is not None and triangles > max_triangles:
                raise LimitError(
                    f"mesh {path.name}: line {lineno}: more than the limit of "
                    f"{max_triangles} triangles",
                    limit="triangles",
                )
            idx: list[int] = []
            for token in parts[1:]:
                try:
                    i = int(token.split("/", 1)[0])
                except ValueError:
                    raise SetupError(f"mesh {path.name}: line {lineno}: malformed face") from None
                i = i - 1 if i > 0 else len(vertices) + i
                if i < 0 or i >= len(vertices) or token.startswith("0"):
                    raise SetupError(
                        f"mesh {path.name}: line {lineno}: face index {token} out of range"
                    )
                idx.append(i)
            if len(idx) < 3:
                raise SetupError(f"mesh {path.name}: line {lineno}: a face needs 3 vertices")
            faces.append(idx)
    if not faces:
        raise SetupError(f"mesh {path.name}: no faces")
    v = np.asarray(vertices, dtype=np.float64)
    tris = [(f[0], f[k], f[k + 1]) for f in faces for k in range(1, len(f) - 1)]
    return v[np.asarray(tris)]


@dataclass(frozen=True)
class OccluderPart:
    """One rigid part of the occluder, placed relative to the anchor.

    Attributes
    ----------
    kind : {"plate", "box", "mesh"}
    size : tuple of float
        Plate: (width x, height z); box: (x, y, z) extents, metres.
    offset : tuple of float
        (x, y, z) of the part's own origin relative to the anchor, metres.
    stand_width : float
        Width (x) of a stand from the floor z = 0 up to the part; 0 for none.
    local_triangles : ndarray, shape (T, 3, 3)
        The part's triangles relative to its origin.
    """

    kind: str
    size: tuple[float, ...]
    offset: tuple[float, float, float]
    stand_width: float
    local_triangles: FloatArray = field(repr=False, compare=False)

    @classmethod
    def plate(
        cls,
        width: float,
        height: float,
        *,
        stand_width: float = 0.0,
        offset: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> OccluderPart:
        """A fronto-parallel flat rectangle, origin at its lower-left corner."""
        return cls(
            "plate",
            (width, height),
            _xyz(offset),
            stand_width,
            rectangle_xz(0.0, width, 0.0, height, 0.0),
        )

    @classmethod
    def box(
        cls,
        size: tuple[float, float, float],
        *,
        stand_width: float = 0.0,
        offset: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> OccluderPart:
        """An axis-aligned box, origin at its (min x, min y, min z) corner."""
        return cls(
            "box",
            tuple(size),
            _xyz(offset),
            stand_width,
            box_triangles(size),
        )

    @classmethod
    def mesh(
        cls,
        triangles: FloatArray,
        *,
        stand_width: float = 0.0,
        offset: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> OccluderPart:
        """Arbitrary triangles (e.g. from :func:`load_obj`), optionally on a stand."""
        lo, hi = triangles.reshape(-1, 3).min(0), triangles.reshape(-1, 3).max(0)
        return cls(
            "mesh",
            tuple(float(s) for s in hi - lo),
            _xyz(offset),
            stand_width,
            np.asarray(triangles, dtype=np.float64),
        )

    def triangles(self, anchor: tuple[float, float, float] | NDArray) -> FloatArray:
        """Absolute triangles of this part with the occluder's anchor at ``anchor``."""
        return self._placed(self.local_triangles, anchor)

    @cached_property
    def shadow_mesh(self) -> tuple[FloatArray, NDArray[np.int8]]:
        """The part's triangles with each plane's merged, and their facing signs (local).

        :func:`~periscope.engine.model.coplanar.merge_coplanar_triangles` of
        :attr:`local_triangles` with the signs of
        :func:`~periscope.engine.model.closed.closed_surface_orientation`
        (0 for an open mesh); a mesh of solids that touch face to face (a
        voxel model) is first rid of the walls between them where what
        remains is closed and encloses them
        (:func:`~periscope.engine.model.closed.drop_interior_faces`). The
        same shadow from every point, from as few triangles as each plane's
        outline needs. Computed once per part.
        """
        triangles = self.local_triangles
        signs = closed_surface_orientation(triangles)
        if signs is None:
            closed = drop_interior_faces(triangles)
            if closed is not None:
                triangles, signs = closed
        return merge_coplanar_triangles(triangles, signs)

    def shadow_triangles(self, anchor: tuple[float, float, float] | NDArray) -> FloatArray:
        """As :meth:`triangles`, the part's own from :attr:`shadow_mesh` (the stand's as there)."""
        return self._placed(self.shadow_mesh[0], anchor)

    def _placed(
        self, local: FloatArray, anchor: tuple[float, float, float] | NDArray
    ) -> FloatArray:
        """``local`` triangles moved to the anchor, the stand's two appended."""
        origin = np.asarray(anchor, dtype=np.float64) + np.asarray(self.offset, dtype=np.float64)
        tris = local + origin
        if self.stand_width > 0.0:
            lo = tris.reshape(-1, 3).min(0)
            hi = tris.reshape(-1, 3).max(0)
            xc = 0.5 * (lo[0] + hi[0])
            yc = 0.5 * (lo[1] + hi[1])
            top = max(float(lo[2]), 0.0)
            half = 0.5 * self.stand_width
            tris = np.concatenate([tris, rectangle_xz(xc - half, xc + half, 0.0, top, yc)])
        return tris


@dataclass(frozen=True)
class Occluder:
    """The occluder: one or more rigid parts sharing one anchor.

    ``position`` is the anchor's (x, y, z) in metres when it is known (the
    setup's ``[occluder] position``), else ``None``.
    """

    parts: tuple[OccluderPart, ...]
    position: tuple[float, float, float] | None = None

    def triangles(self, anchor: tuple[float, float, float] | NDArray) -> FloatArray:
        """All triangles, shape (T, 3, 3), with the anchor at ``anchor`` (metres)."""
        return np.concatenate([p.triangles(anchor) for p in self.parts])

    @property
    def is_flat_plate(self) -> bool:
        """True when the occluder is one fronto-parallel plate (with or without a stand).

        Such an occluder is a union of axis-aligned rectangles in one plane
        y = const with disjoint interiors (the plate, and the stand below
        it), whose shadows can be integrated exactly (:meth:`rectangles`).
        """
        return len(self.parts) == 1 and self.parts[0].kind == "plate"

    def rectangles(self, anchor: tuple[float, float, float] | NDArray) -> FloatArray:
        """The flat plate and its stand as rectangles, shape (R, 5), metres.

        Row ``(x0, x1, z0, z1, y)``: the rectangle [x0, x1] × [z0, z1] in the
        plane at distance y from the scene; R is 2 with a stand, else 1 (a
        stand of zero height, for an anchor on the floor, is kept as an empty
        rectangle so that R does not depend on the anchor).

        Raises
        ------
        ValueError
            When the occluder is not a single plate (:attr:`is_flat_plate`).
        """
        if not self.is_flat_plate:
            raise ValueError("rectangles() needs an occluder made of one plate")
        part = self.parts[0]
        x0, y, z0 = np.asarray(anchor, dtype=np.float64) + np.asarray(part.offset)
        width, height = part.size
        rects = [(x0, x0 + width, z0, z0 + height, y)]
        if part.stand_width > 0.0:
            xc, half = x0 + 0.5 * width, 0.5 * part.stand_width
            top = max(float(z0), 0.0)
            rects.append((xc - half, xc + half, 0.0, top, y))
        return np.asarray(rects, dtype=np.float64)

    def shadow_triangles(self, anchor: tuple[float, float, float] | NDArray) -> FloatArray:
        """All triangles as :meth:`triangles`, each part's planes merged.

        Each part's come from :attr:`OccluderPart.shadow_mesh`: the union of
        their shadows from every point is that of :meth:`triangles`; what
        the coverage kernel projects.
        """
        return np.concatenate([p.shadow_triangles(anchor) for p in self.parts])

    def shadow_facing_signs(self) -> NDArray[np.int8]:
        """Per triangle of :meth:`shadow_triangles`: +1 for a closed surface's, 0 for any other.

        A part whose triangles form closed orientable surfaces, as given or
        once the walls between its solids are dropped
        (:attr:`OccluderPart.shadow_mesh`), gets +1 (its merged triangles'
        vertex order carries the orientation); open parts and stands get 0
        (every triangle counts).
        """
        signs = []
        for p in self.parts:
            signs.append(p.shadow_mesh[1])
            signs.append(np.zeros(2 if p.stand_width > 0.0 else 0, np.int8))
        return np.concatenate(signs)

    @property
    def triangle_count(self) -> int:
        """Number of triangles (the same for every anchor position)."""
        return int(self.triangles((0.0, 0.5, 0.1)).shape[0])
