"""``periscope bench meshes``: the mesh kernel's time against triangle count and wall size.

The occluder of each point is a closed sphere of the preset plate's size
(:func:`sphere_mesh`, about the requested number of triangles), at the
setup's occluder position, so that the shadow is the same at every count
and only the mesh's resolution changes; each point also times the same
sphere given as an open triangle soup (its closed-surface culling off), the
case of a mesh whose triangles do not form closed surfaces, up to a
triangle count (the soup's sweep grows with the mesh, and at thousands of
triangles it alone would take most of the benchmark's time).

The event sweep has no fixed operation count per ray, so no fraction of the
device's peak is measured for it; instead each point gives the time that
the direct evaluation, point-sampled ray casting at (5 + 6T) flop per ray
(:mod:`periscope.engine.bench.transport`), would need at the device's
peak rate: the kernel's speed-up over the best ray casting could do.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from periscope.engine.bench.peak import DEFAULT_PEAK_GFLOPS, ray_casting_at_peak_s
from periscope.engine.bench.transport import peak_rss_bytes
from periscope.engine.errors import InputError
from periscope.engine.model.geometry import OccluderPart
from periscope.engine.model.opencl import get_state
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import TransportModel

#: The sweep of the issue "meshes fast": triangle counts and wall grids.
MESH_TRIANGLES = (12, 100, 336, 1000, 5000)
MESH_WALLS = ((63, 63), (126, 126), (252, 252))
#: The open soup is timed up to this many triangles by default.
OPEN_SOUP_MAX_TRIANGLES = 5000


def sphere_mesh(triangles: int, diameter: float) -> NDArray[np.float64]:
    """A closed, consistently oriented latitude–longitude sphere, shape (T, 3, 3), metres.

    ``n`` rings and ``k`` meridians give T = 2k(n − 1) triangles (fans at the
    poles); (n, k) with k between n and 3n is chosen for T nearest
    ``triangles`` (12, 100, 336, 1000 and 5000 are met exactly). The
    sphere's bounding box has its minimum corner at the origin (the anchor).
    """
    n, n_lon = min(
        ((rings, max(3, round(triangles / (2 * (rings - 1))))) for rings in range(2, 200)),
        key=lambda nk: (
            abs(2 * nk[1] * (nk[0] - 1) - triangles),
            not nk[0] <= nk[1] <= 3 * nk[0],
        ),
    )
    r = 0.5 * diameter
    theta = np.linspace(0.0, np.pi, n + 1)
    phi = np.arange(n_lon) * (2 * np.pi / n_lon)

    def vertex(i: int, j: int) -> NDArray[np.float64]:
        if i in (0, n):
            return np.array([0.0, 0.0, r if i == 0 else -r]) + r
        t, p = theta[i], phi[j % n_lon]
        return r * np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)]) + r

    tris = []
    for i in range(n):
        for j in range(n_lon):
            a, b, c, d = vertex(i, j), vertex(i + 1, j), vertex(i + 1, j + 1), vertex(i, j + 1)
            if i > 0:
                tris.append([a, b, d])
            if i < n - 1:
                tris.append([b, c, d])
    return np.asarray(tris)


@dataclass
class MeshPoint:
    """One (triangle count, wall grid) of :func:`bench_meshes`; times in seconds."""

    triangles: int
    wall_shape: tuple[int, int]
    m: int
    n: int
    subsamples: int
    setup_s: float
    kernel_s: float
    open_kernel_s: float | None
    shadowed_fraction: float
    ray_casting_at_peak_s: float


@dataclass
class MeshBench:
    """Result of :func:`bench_meshes`."""

    setup: str
    device: str
    position: tuple[float, float, float]
    diameter: float
    peak_gflops: float
    points: list[MeshPoint] = field(default_factory=list)
    peak_rss_bytes: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly figures."""
        out = asdict(self)
        out["benchmark"] = "meshes"
        return out


def _timed(
    grid: Setup, part: OccluderPart, position: tuple[float, float, float], repeats: int
) -> tuple[float, float, NDArray[np.float32], TransportModel]:
    """Set-up time, median kernel time, the matrix and the model of ``part`` on ``grid``."""
    s = dataclasses.replace(grid, occluder=dataclasses.replace(grid.occluder, parts=(part,)))
    t0 = time.perf_counter()
    model = TransportModel(s, visibility="coverage")
    a = model.matrix(position)
    build = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        model.matrix(position)
        runs.append(time.perf_counter() - t0)
    return build, float(np.median(runs)), a, model


def bench_meshes(
    setup: Setup,
    *,
    triangles: Sequence[int] = MESH_TRIANGLES,
    walls: Sequence[tuple[int, int]] = MESH_WALLS,
    repeats: int = 2,
    open_soup_up_to: int = OPEN_SOUP_MAX_TRIANGLES,
    peak_gflops: float = DEFAULT_PEAK_GFLOPS,
    progress: Callable[[int, int], None] | None = None,
) -> MeshBench:
    """Time A(p_o) of the coverage kernel for spheres of ``triangles`` on ``walls``.

    Each point builds its :class:`TransportModel` (``setup_s``: program,
    upload, clustering and the unoccluded sums), runs it once, then takes
    the median of ``repeats`` runs (``kernel_s``), and the same for the
    sphere as an open soup (``open_kernel_s``, None above
    ``open_soup_up_to`` triangles). ``shadowed_fraction`` is the fraction of
    (m, n) entries the sphere darkens by more than 0.1 %.
    ``ray_casting_at_peak_s`` is
    :func:`~periscope.engine.bench.peak.ray_casting_at_peak_s` of the
    point's M·N·L rays at ``peak_gflops``, the device's peak
    single-precision GFLOP/s.
    """
    if setup.occluder.position is None:
        raise InputError("the setup has no [occluder] position")
    if repeats < 1:
        raise InputError(f"repeats: expected at least 1, got {repeats}")
    position = setup.occluder.position
    diameter = float(max(setup.occluder.parts[0].size))
    result = MeshBench(
        setup=setup.name,
        device=get_state().describe(),
        position=position,
        diameter=diameter,
        peak_gflops=float(peak_gflops),
    )
    total = len(triangles) * len(walls)
    for i, count in enumerate(triangles):
        tris = sphere_mesh(count, diameter)
        closed = OccluderPart.mesh(tris)
        # the same triangles, one of them nudged off the shared vertices: no closed surface
        soup = tris.copy()
        soup[0, 0] += 1e-12
        for j, wall in enumerate(walls):
            grid = setup.with_wall_shape(wall)

            build, kernel, a, model = _timed(grid, closed, position, repeats)
            open_kernel = None
            if len(tris) <= open_soup_up_to:
                _, open_kernel, b, _ = _timed(grid, OccluderPart.mesh(soup), position, repeats)
                if not np.allclose(a, b, rtol=0, atol=1e-5 * float(a.max())):
                    raise AssertionError("closed-surface culling changed the matrix")
            free = model.matrix((-10.0, position[1], position[2]))  # far outside the light
            shadowed = float(np.mean(a < free * (1 - 1e-3)))
            result.points.append(
                MeshPoint(
                    triangles=len(tris),
                    wall_shape=wall,
                    m=grid.wall.size,
                    n=grid.scene.size,
                    subsamples=grid.scene.subsamples,
                    setup_s=build,
                    kernel_s=kernel,
                    open_kernel_s=open_kernel,
                    shadowed_fraction=shadowed,
                    ray_casting_at_peak_s=ray_casting_at_peak_s(
                        grid.wall.size * grid.scene.size * grid.scene.subsamples**2,
                        len(tris),
                        peak_gflops,
                    ),
                )
            )
            if progress is not None:
                progress(i * len(walls) + j + 1, total)
    result.peak_rss_bytes = peak_rss_bytes()
    return result
