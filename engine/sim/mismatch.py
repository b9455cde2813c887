"""Simulated model mismatch: captures made with a slightly different world.

Real photos differ from the model that inverts them (``shared/real-photos.md``):
the emitter's fall-off, the occluder's true shape, the wall's albedo, the
camera's vignetting, inter-reflections. Each named perturbation here changes
the *simulation* only; the inversion keeps the nominal setup, so a benchmark
can measure how far each one moves the occluder estimate and how much it
costs the reconstruction.

Geometric and emitter perturbations change the setup that renders the
capture (:func:`mismatched_setup`):

``falloff18``
    The emitter's vertical fall-off exponent is 18 instead of the setup's
    (20 for ``nature2019``): μ_v = cos(atan(Δz / D))^18.
``rounded_corner``
    Each flat plate's top-right corner (largest x, largest z) is rounded with
    radius r = 1.5 cm: the plate becomes the convex polygon (0, 0), (w, 0),
    (w, h − r), the quarter circle of radius r centred at (w − r, h − r)
    (16 segments), (0, h), in the plate's plane, fan-triangulated from its
    lower-left corner as a mesh part; the stand is kept (same width, same
    place: the mesh's bounding box is the plate's).
``thick_stand``
    Every stand is 12 mm wide instead of its nominal width (7 mm).
``tilt``
    Each flat plate is rotated by 4° about the vertical (z) axis through its
    centre, as a mesh part: a point (x, y) of the plate moves to
    (x_c + (x − x_c) cos θ − (y − y_c) sin θ, y_c + (x − x_c) sin θ + (y − y_c) cos θ),
    so its edges lie ±(w/2) sin 4° ≈ ±2.7 mm off the nominal depth. The
    stand is kept, fronto-parallel and centred under the plate (a 4° turn of
    a 7 mm strip changes its shadow by hundredths of a millimetre).

Photometric perturbations act on the wall's noiseless signal s (direct
irradiance plus ambient light, per channel, units of A f) before the noise
is drawn, through :func:`simulate_capture`'s hooks. With u, v ∈ [−1, 1] the
wall pixel centres' normalized coordinates (u along x, v along z, ±1 at the
wall region's edges):

``albedo``
    s ← (1 + 0.1 p(u, v)) s with p = sin(π u + 0.5) · cos(π v / 2) scaled to
    max |p| = 1: a grey albedo varying smoothly by ±10 % (about one period
    across the wall horizontally, half of one vertically).
``vignetting``
    s ← (1 − 0.2 ρ²) s with ρ² = (u² + v²) / 2: 1 at the centre, 0.8 at the
    corners.
``second_bounce``
    s ← s + 0.03 · mean(s) · K∗s / mean(K∗s), K a Gaussian blur of standard
    deviation σ = wall_cols / 4 pixels (a quarter of the wall width; edges
    reflected), per channel: a weak, smooth inter-reflection whose mean is
    3 % of the signal's mean.

``none`` is the nominal capture: exactly :func:`simulate_capture` with the
same model and seed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray
from periscope.engine.errors import InputError
from periscope.engine.model.geometry import Occluder, OccluderPart
from periscope.engine.model.setup import Setup
from periscope.engine.sim.simulate import CaptureModel, simulate_capture

#: Mismatch names → a short description (``none`` is the nominal capture).
MISMATCHES: dict[str, str] = {
    "none": "the nominal model (no mismatch)",
    "falloff18": "emitter vertical fall-off exponent 18 instead of the setup's",
    "rounded_corner": "plate's top-right corner rounded, radius 1.5 cm",
    "thick_stand": "stand 12 mm wide instead of 7 mm",
    "tilt": "plate rotated 4 degrees about the vertical axis through its centre",
    "albedo": "wall albedo varying smoothly by +-10 %",
    "vignetting": "camera vignetting, 1 - 0.2 r^2 (20 % at the corners)",
    "second_bounce": "weak inter-reflection: 3 % of the mean, blurred (sigma = wall width / 4)",
}

#: Perturbations that change the rendering setup (the others act on the signal).
GEOMETRIC = ("falloff18", "rounded_corner", "thick_stand", "tilt")

FALLOFF_VERTICAL = 18.0
CORNER_RADIUS = 0.015
CORNER_SEGMENTS = 16
STAND_WIDTH = 0.012
TILT_DEGREES = 4.0
ALBEDO_AMPLITUDE = 0.1
VIGNETTING = 0.2
SECOND_BOUNCE = 0.03


def _check_kind(kind: str) -> None:
    if kind not in MISMATCHES:
        known = ", ".join(MISMATCHES)
        raise InputError(f"unknown mismatch '{kind}' (known: {known})")


# ---------------------------------------------------------------- geometry


def rounded_plate_triangles(
    width: float, height: float, radius: float, *, segments: int = CORNER_SEGMENTS
) -> NDArray[np.float64]:
    """A plate with its top-right corner rounded, as triangles (T, 3, 3), metres.

    The plate lies in the plane y = 0 with its lower-left corner at the
    origin; the polygon (see the module docstring) is convex, so a fan from
    the lower-left corner triangulates it.
    """
    if not 0 < radius <= min(width, height):
        raise InputError(f"corner radius {radius} m does not fit a {width} x {height} m plate")
    angles = np.linspace(0.0, 0.5 * np.pi, segments + 1)
    arc = np.stack(
        [width - radius + radius * np.cos(angles), height - radius + radius * np.sin(angles)],
        axis=1,
    )
    xz = np.concatenate([[[0.0, 0.0], [width, 0.0]], arc, [[0.0, height]]])
    # drop repeated points (radius equal to a side makes the arc start on a corner)
    keep = np.ones(len(xz), dtype=bool)
    keep[1:] = np.any(np.abs(np.diff(xz, axis=0)) > 1e-12, axis=1)
    xz = xz[keep]
    verts = np.stack([xz[:, 0], np.zeros(len(xz)), xz[:, 1]], axis=1)
    fan = [(0, k, k + 1) for k in range(1, len(verts) - 1)]
    return verts[np.asarray(fan)]


def tilted_plate_triangles(width: float, height: float, degrees: float) -> NDArray[np.float64]:
    """A plate rotated by ``degrees`` about the vertical axis through its centre, (2, 3, 3).

    Positive angles turn the plate's right edge (larger x) away from the scene
    (towards larger y).
    """
    tris = OccluderPart.plate(width, height).local_triangles.copy()
    theta = np.deg2rad(degrees)
    c, s = np.cos(theta), np.sin(theta)
    xc, yc = 0.5 * width, 0.0
    dx, dy = tris[..., 0] - xc, tris[..., 1] - yc
    tris[..., 0] = xc + dx * c - dy * s
    tris[..., 1] = yc + dx * s + dy * c
    return tris


def _mesh_part(part: OccluderPart, triangles: NDArray) -> OccluderPart:
    """A mesh part with ``part``'s offset and stand."""
    return OccluderPart.mesh(triangles, stand_width=part.stand_width, offset=part.offset)


def _replace_parts(
    setup: Setup, kind: str, change: Callable[[OccluderPart], OccluderPart | None]
) -> Setup:
    parts, changed = [], 0
    for part in setup.occluder.parts:
        new = change(part)
        changed += new is not None
        parts.append(part if new is None else new)
    if not changed:
        raise InputError(f"mismatch '{kind}': the setup's occluder has no part it applies to")
    occ = Occluder(tuple(parts), setup.occluder.position)
    return dataclasses.replace(setup, occluder=occ)


def mismatched_setup(setup: Setup, kind: str) -> Setup:
    """The setup that renders a capture with mismatch ``kind`` (see the module docstring).

    Photometric kinds (and ``none``) return ``setup`` itself.

    Raises
    ------
    InputError
        For an unknown kind, or one the setup's occluder has nothing to apply
        to (no flat plate, no stand).
    """
    _check_kind(kind)
    if kind == "falloff18":
        em = dataclasses.replace(setup.emitter, falloff_vertical=FALLOFF_VERTICAL)
        return dataclasses.replace(setup, emitter=em)
    if kind == "rounded_corner":
        return _replace_parts(
            setup,
            kind,
            lambda p: (
                _mesh_part(p, rounded_plate_triangles(p.size[0], p.size[1], CORNER_RADIUS))
                if p.kind == "plate"
                else None
            ),
        )
    if kind == "thick_stand":
        return _replace_parts(
            setup,
            kind,
            lambda p: (
                dataclasses.replace(p, stand_width=STAND_WIDTH) if p.stand_width > 0 else None
            ),
        )
    if kind == "tilt":
        return _replace_parts(
            setup,
            kind,
            lambda p: (
                _mesh_part(p, tilted_plate_triangles(p.size[0], p.size[1], TILT_DEGREES))
                if p.kind == "plate"
                else None
            ),
        )
    return setup


# ---------------------------------------------------------------- photometry


def wall_coordinates(shape: tuple[int, int]) -> tuple[NDArray, NDArray]:
    """(u, v) of the wall pixel centres, each (rows, cols), in [−1, 1].

    u grows with x (column 0 = smallest x), v with z (row 0 = top); ±1 are
    the wall region's edges.
    """
    rows, cols = shape
    u = (np.arange(cols) + 0.5) / cols * 2.0 - 1.0
    v = 1.0 - (np.arange(rows) + 0.5) / rows * 2.0
    vv, uu = np.meshgrid(v, u, indexing="ij")
    return uu, vv


def albedo_gain(shape: tuple[int, int], amplitude: float = ALBEDO_AMPLITUDE) -> NDArray:
    """1 + amplitude · p(u, v), p = sin(πu + 0.5)·cos(πv/2) / max|p|; (rows, cols)."""
    u, v = wall_coordinates(shape)
    p = np.sin(np.pi * u + 0.5) * np.cos(0.5 * np.pi * v)
    return 1.0 + amplitude * p / max(float(np.abs(p).max()), 1e-300)


def vignetting_gain(shape: tuple[int, int], strength: float = VIGNETTING) -> NDArray:
    """1 − strength · ρ², ρ² = (u² + v²)/2 (0 at the centre, 1 at the corners); (rows, cols)."""
    u, v = wall_coordinates(shape)
    return 1.0 - strength * 0.5 * (u**2 + v**2)


def second_bounce(signal: NDArray, fraction: float = SECOND_BOUNCE) -> NDArray[np.float64]:
    """fraction · mean(s) · K∗s / mean(K∗s) per channel, K Gaussian with σ = cols / 4 px.

    ``signal`` is (rows, cols, channels); the result has its shape.
    """
    from scipy.ndimage import gaussian_filter

    s = np.asarray(signal, dtype=np.float64)
    sigma = 0.25 * s.shape[1]
    blurred = gaussian_filter(s, sigma=(sigma, sigma, 0.0), mode="reflect")
    mean_s = s.mean(axis=(0, 1), keepdims=True)
    mean_b = np.maximum(blurred.mean(axis=(0, 1), keepdims=True), 1e-300)
    return fraction * mean_s * blurred / mean_b


def photometric_hooks(
    setup: Setup, kind: str
) -> tuple[NDArray | None, Callable[[NDArray], NDArray] | None]:
    """(wall_gain, extra_signal) for :func:`simulate_capture` (both None when not photometric)."""
    _check_kind(kind)
    if kind == "albedo":
        return albedo_gain(setup.wall.shape), None
    if kind == "vignetting":
        return vignetting_gain(setup.wall.shape), None
    if kind == "second_bounce":
        return None, second_bounce
    return None, None


def simulate_mismatched(
    setup: Setup,
    scene: NDArray,
    position: Sequence[float],
    kind: str,
    *,
    model: CaptureModel | None = None,
    seed: int | None = None,
    transport: NDArray | None = None,
) -> NDArray[np.float32]:
    """A capture of ``scene`` made with mismatch ``kind`` (see the module docstring).

    Parameters
    ----------
    setup : Setup
        The nominal setup (what the inversion will assume).
    scene : ndarray, (rows, cols, 3)
        Linear scene radiance at the setup's scene shape.
    position : (x, y, z)
        Occluder anchor, metres. For ``tilt`` the plate turns about its centre,
        so the nominal anchor stays the truth to compare an estimate with.
    kind : str
        A key of :data:`MISMATCHES`.
    model : CaptureModel, optional
        Noise, ambient light and sampling, as for :func:`simulate_capture`.
    seed : int, optional
        Noise seed; ``kind="none"`` reproduces ``simulate_capture`` with it.
    transport : ndarray, optional
        The fine transport matrix of ``mismatched_setup(setup, kind)`` at
        ``position`` (:func:`fine_transport`), to reuse across captures.

    Returns
    -------
    ndarray, (wall_rows, wall_cols, 3), float32
        In the units of A f, as :func:`simulate_capture`.
    """
    render = mismatched_setup(setup, kind)
    gain, extra = photometric_hooks(setup, kind)
    return simulate_capture(
        render,
        scene,
        position,
        model=model,
        seed=seed,
        transport=transport,
        wall_gain=gain,
        extra_signal=extra,
    )


#: Mismatches that are a gain on the wall image, which a flat field measures.
FLAT_FIELD_KINDS = ("albedo", "vignetting")


def simulate_flat_field(
    setup: Setup, kind: str, *, photons: float, seed: int | None = None
) -> NDArray[np.float32]:
    """A flat-field capture of the bare wall for mismatch ``kind``.

    The wall evenly lit (irradiance 1, grey) and seen through the kind's
    wall gain (:func:`albedo_gain`, :func:`vignetting_gain`; 1 for the
    others), Poisson noise at ``photons`` photo-electrons at the brightest
    pixel. Returns (rows, cols, 3), float32, brightest pixel about 1
    (:func:`periscope.engine.capture.flatfield.flat_field_gain` normalizes it).
    """
    gain, _ = photometric_hooks(setup, kind)
    rows, cols = setup.wall.shape
    signal = np.ones((rows, cols, 3)) if gain is None else np.repeat(gain[:, :, None], 3, axis=2)
    expected = float(photons) * signal / float(signal.max())
    counts = np.random.default_rng(seed).poisson(expected)
    return (counts / float(photons)).astype(np.float32)
