"""Shared pieces of the search: stage grids, validity, line searches along axes and rays."""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray
from periscope.engine.arrays import resize_area
from periscope.engine.inverse.normal import back_project, background_model
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import TransportModel

#: ``progress(stage, fraction)``: what every stage reports to.
ProgressFn = Callable[[str, float], None]

#: Axis names of a coordinate round and their index in a position (x, y, z).
AXES = {"x": 0, "y": 1, "z": 2}


def at_most(shape: tuple[int, int], limit: tuple[int, int]) -> tuple[int, int]:
    """``shape`` capped at ``limit`` along each axis."""
    return (min(shape[0], limit[0]), min(shape[1], limit[1]))


def stage_setup(
    setup: Setup, wall: tuple[int, int] | None, scene: tuple[int, int] | None, sub: int | None
) -> Setup:
    """The setup on a stage's reduced grids, each capped at the setup's own."""
    s = setup
    if wall is not None:
        s = s.with_wall_shape(at_most(wall, setup.wall.shape))
    if scene is not None:
        s = s.with_scene_shape(at_most(scene, setup.scene.shape))
    if sub is not None:
        s = s.with_subsamples(min(sub, setup.scene.subsamples))
    return s


def block_resize(y: NDArray, shape: tuple[int, int]) -> NDArray[np.float64]:
    """Resize a measurement (rows, cols, C) to ``shape`` by area averaging."""
    return resize_area(np.asarray(y, dtype=np.float64), shape)


def is_valid(setup: Setup, p: NDArray) -> bool:
    """Whether the occluder anchored at ``p`` lies strictly between the scene and the wall."""
    tris = setup.occluder.triangles(p)
    return bool(tris[..., 1].min() > 0.0 and tris[..., 1].max() < setup.wall.distance)


def projected_data(
    y: NDArray, wall_shape: tuple[int, int], difference: bool
) -> tuple[NDArray[np.float64], NDArray]:
    """What every candidate's score needs of the measurement y (M, C).

    With d = P D_v y (:func:`background_model`): ‖d_c‖² per channel (C,)
    and D_vᵀd (M, C) in float32 (:func:`back_project`), from which
    Bᵀd = Aᵀ(D_vᵀd) for each candidate's A.
    """
    d = background_model(y, wall_shape, difference=difference)
    norm2 = np.maximum((d**2).sum(axis=0), 1e-300)
    return norm2, back_project(d, wall_shape, difference=difference)


def as_xyz(p: NDArray | Sequence[float]) -> tuple[float, float, float]:
    """A position as a tuple of three floats (metres)."""
    return (float(p[0]), float(p[1]), float(p[2]))


class Criterion(abc.ABC):
    """A misfit to minimize over anchor positions (lower is better).

    Holds what every criterion needs: the stage's setup and transport model,
    the measurement area-resized to the stage's wall grid, (rows, cols, C),
    the count of transport evaluations, and the top eigenvector of the last
    position's Gram matrix: successive positions are millimetres apart, so
    each power iteration for σ₁ starts from the previous one's vector.
    """

    def __init__(self, setup: Setup, y: NDArray, difference: bool) -> None:
        self.setup = setup
        self.model = TransportModel(setup)
        self.y = block_resize(y, setup.wall.shape)
        self.difference = difference
        self.evaluations = 0
        self.top = np.ones(setup.scene.size)

    def values(
        self, positions: NDArray, on_each: Callable[[], None] | None = None
    ) -> NDArray[np.float64]:
        """The misfit at each anchor position (C, 3); +inf where the occluder is invalid.

        ``on_each()`` is called after each valid position's fit.
        """
        return self._atis_valid(positions, self._value, 1, on_each)[:, 0]

    def _atis_valid(
        self,
        positions: NDArray,
        fit: Callable[[NDArray], float | tuple[float, ...]],
        width: int,
        on_each: Callable[[], None] | None = None,
    ) -> NDArray[np.float64]:
        """``fit(A(p))`` (``width`` numbers) at each position, (C, width); +inf where invalid.

        ``on_each()`` is called after each valid position's fit.
        """
        out = np.full((len(positions), width), np.inf)
        ok = [i for i, p in enumerate(positions) if is_valid(self.setup, p)]
        # the device computes the next matrices while the host evaluates these
        for i, a in zip(ok, self.model.iter_matrices(positions[ok]), strict=True):
            out[i] = fit(a)
            if on_each is not None:
                on_each()
        self.evaluations += len(ok)
        return out

    @abc.abstractmethod
    def _value(self, a: NDArray) -> float:
        """The misfit for one transport matrix A (M, N) on the stage's grids."""


def scene_centre(setup: Setup) -> NDArray[np.float64]:
    """Centre of the scene region (x, 0, z), metres: the origin of the depth rays."""
    return np.array([np.mean(setup.scene.x_range), 0.0, np.mean(setup.scene.z_range)])


def along_ray(p: NDArray, centre: NDArray, depth: float) -> NDArray[np.float64]:
    """The point at distance ``depth`` from the scene on the ray from ``centre`` through ``p``.

    Moving the occluder along this ray keeps its shadow, as lit from the
    middle of the hidden scene, in place on the wall: the direction the
    residual's valley runs in.
    """
    return centre + (np.asarray(p, dtype=np.float64) - centre) * (depth / float(p[1] - centre[1]))


def lattice_step(setup: Setup, position: NDArray | Sequence[float]) -> NDArray[np.float64]:
    """Occluder moves (Δx, Δz) in metres that shift its shadow pattern by one scene patch.

    A ray from the wall point w through the occluder point o meets the
    scene plane at w + (o − w)·D/(D − y), so moving the occluder by δ
    moves every ray's scene end by δ·D/(D − y); one patch (width w_p,
    height h_p) is therefore δ = (w_p, h_p)·(D − y)/D, y the anchor's depth.
    """
    shrink = (setup.wall.distance - float(position[1])) / setup.wall.distance
    return np.array([setup.scene.patch_width, setup.scene.patch_height]) * shrink


def axis_candidates(
    centre: NDArray, axis: int, span: float, n: int, box, ray_centre: NDArray | None = None
) -> NDArray:
    """``n`` points over ± ``span`` along ``axis`` through ``centre``, clipped to ``box``.

    With ``ray_centre``, the points of the depth axis (1) lie on the ray from
    ``ray_centre`` through ``centre`` (:func:`along_ray`) instead of on a line
    of constant x and z.
    """
    lo, hi = box[axis]
    values = np.linspace(centre[axis] - span, centre[axis] + span, n)
    values = np.unique(np.clip(values, lo, hi))
    return np.array([moved_point(centre, axis, float(v), ray_centre) for v in values])


def moved_point(
    p: NDArray, axis: int, value: float, ray_centre: NDArray | None = None
) -> NDArray[np.float64]:
    """``p`` with coordinate ``axis`` set to ``value`` (a new array); with
    ``ray_centre``, a depth (axis 1) move keeps to the ray from it (:func:`along_ray`)."""
    if axis == 1 and ray_centre is not None:
        return along_ray(p, ray_centre, value)
    q = np.array(p, dtype=np.float64)
    q[axis] = value
    return q


def coordinate_search(
    crit: Criterion,
    setup: Setup,
    start: NDArray | Sequence[float],
    rounds: Sequence[tuple[tuple[float, float, float], int, str]],
    stage: str,
    progress: ProgressFn | None,
    *,
    ray_centre: NDArray | None = None,
) -> tuple[NDArray, list[dict], int]:
    """Line minima along the axes of each round in turn; with ``ray_centre`` the
    depth moves follow the ray from it through the current point (:func:`along_ray`)."""
    box = (setup.search.x, setup.search.y, setup.search.z)
    current = np.asarray(start, dtype=np.float64).copy()
    trace = []
    total = sum(len(order) for _, _, order in rounds)
    step = 0
    for r, (spans, points, order) in enumerate(rounds):
        for axis_name in order:
            axis = AXES[axis_name]
            value, cands, vals = line_minimum(
                crit, current, axis, spans[axis], points, box, ray_centre=ray_centre
            )
            current = moved_point(current, axis, value, ray_centre)
            trace.append(
                {
                    "round": r,
                    "axis": axis_name,
                    "values": cands[:, axis].tolist(),
                    "residual": np.where(np.isfinite(vals), vals, np.nan).tolist(),
                }
            )
            step += 1
            if progress is not None:
                progress(stage, step / total)
    return current, trace, crit.evaluations


def line_minimum(
    crit: Criterion,
    centre: NDArray,
    axis: int,
    span: float,
    points: int,
    box,
    *,
    max_shifts: int = 4,
    ray_centre: NDArray | None = None,
) -> tuple[float, NDArray, NDArray]:
    """Minimize R along one axis: a window of ``points`` over ± ``span``, moved while
    the lowest value sits on its edge (at most ``max_shifts`` times, never out of
    ``box``), then a parabolic step. Returns the value and all candidates and residuals.
    """
    lo, hi = box[axis]
    cands = axis_candidates(
        np.asarray(centre, dtype=np.float64), axis, span, points, box, ray_centre
    )
    vals = crit.values(cands)
    for _ in range(max_shifts):
        if not np.isfinite(vals).any():
            break
        i = int(np.nanargmin(np.where(np.isfinite(vals), vals, np.nan)))
        edge = cands[i, axis]
        at_edge = (i == 0 and edge > lo + 1e-12) or (i == len(cands) - 1 and edge < hi - 1e-12)
        if not at_edge:
            break
        p = moved_point(cands[i], axis, edge + (span if i else -span), ray_centre)
        more = axis_candidates(p, axis, span, points, box, ray_centre)
        new = ~np.isin(more[:, axis], cands[:, axis])
        cands = np.concatenate([cands, more[new]])
        vals = np.concatenate([vals, crit.values(more[new])])
        order = np.argsort(cands[:, axis])
        cands, vals = cands[order], vals[order]
    if not np.isfinite(vals).any():
        return float(centre[axis]), cands, vals
    return parabolic_minimum(cands[:, axis], vals), cands, vals


def parabolic_minimum(x: NDArray, f: NDArray) -> float:
    """Minimizer of a parabola through the best sample and its neighbours."""
    i = int(np.nanargmin(np.where(np.isfinite(f), f, np.nan)))
    if i == 0 or i == len(x) - 1 or not np.isfinite(f[i - 1]) or not np.isfinite(f[i + 1]):
        return float(x[i])
    x0, x1, x2 = x[i - 1], x[i], x[i + 1]
    f0, f1, f2 = f[i - 1], f[i], f[i + 1]
    denom = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (f1 - f0) + x1 * (f0 - f2) + x0 * (f2 - f1)) / denom
    b = (x2**2 * (f0 - f1) + x1**2 * (f2 - f0) + x0**2 * (f1 - f2)) / denom
    if a <= 0:
        return float(x1)
    return float(np.clip(-b / (2 * a), x0, x2))
