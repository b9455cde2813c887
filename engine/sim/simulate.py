"""Simulated captures: what the camera would record for a known hidden scene.

The simulator uses a *finer and different* discretization than the
reconstruction (no inverse crime): ``fine`` times more samples (cells) per
patch axis, ``wall_oversample``² points per wall pixel averaged (the
camera integrates over each block of sensor pixels, the reconstruction
takes the pixel centre) and, when the scene is given at k times the
setup's scene shape, a scene with k × k pixels of its own in every patch
of the reconstruction grid (the benchmarks, the demo, ``periscope
simulate`` and the full-size test draw their scenes at k =
``SCENE_OVERSAMPLE``; their ground truth is the area average onto the
reconstruction grid, :func:`reference_scene`; the small test grids, 5 cm
patches, draw on the grid itself). A scene drawn on the reconstruction
grid fits the inversion's piecewise-constant patches exactly; a real one
does not: with the bars drawn at 4× and shifted by ¼, ½ or ¾ of a patch,
the data fit of stage 3 put its x minimum 1–3 mm off the true position
(0 mm unshifted), and at full size the benchmark's errors grew from
0.03–0.56 to 0.03–2.38 cm.

Measurement model, per colour channel c and wall pixel m::

    s_mc = (A_fine f_c)_m + b_mc
    y_mc = [Poisson(k s_mc) + Normal(0, σ_read²)] / k,  k = photons / max(s)

with b a smooth ambient term ``ambient · mean(A f_c) · (1 + t_x u + t_z v)``
(u, v ∈ [−1, 1] across the wall: a tilt). y is in the units of A f (the
peak pixel collects ``photons`` photo-electrons).

Two optional hooks perturb the noiseless signal before the noise is drawn
(used by :mod:`periscope.engine.sim.mismatch` to simulate model mismatch)::

    s ← s + e(s)        (``extra_signal``: e.g. a weak second bounce)
    s ← G ⊙ s           (``wall_gain``: e.g. wall albedo, camera vignetting)

Without them the capture is exactly the one above.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from periscope.engine.errors import InputError
from periscope.engine.model.ambient import ambient_pattern
from periscope.engine.model.setup import Setup, check_occluder_position
from periscope.engine.model.transport import TransportModel
from periscope.engine.sim.scene_io import resize_area
from periscope.engine.sim.scenes import builtin_scene

#: Scene pixels per reconstruction-patch axis of the scenes that the benchmarks,
#: ``periscope demo`` and ``periscope simulate`` render.
SCENE_OVERSAMPLE = 2


@dataclass(frozen=True)
class CaptureModel:
    """Knobs of the simulated camera and room.

    Attributes
    ----------
    photons : float
        Photo-electrons at the brightest pixel (shot noise); ``inf`` for none.
    read_noise : float
        Read-noise standard deviation, electrons.
    ambient : float
        Smooth background as a fraction of the mean signal per channel.
    ambient_tilt : (float, float)
        Relative slope of the background across the wall in x and z.
    fine : int
        Factor on the setup's subsamples per patch axis.
    wall_oversample : int
        Points per wall-pixel axis averaged into each measurement.
    visibility : {"auto", "rays", "area", "coverage"}
        The transport kernel of the fine model (:class:`TransportModel`).
    """

    photons: float = 1e6
    read_noise: float = 0.0
    ambient: float = 0.0
    ambient_tilt: tuple[float, float] = (0.3, -0.2)
    fine: int = 2
    wall_oversample: int = 2
    visibility: str = "auto"


def scene_factor(setup: Setup, scene_shape: tuple[int, ...]) -> int:
    """k with ``scene_shape`` = k × the setup's scene shape (k ≥ 1), else InputError."""
    rows, cols = setup.scene.shape
    k = scene_shape[0] // rows
    if k < 1 or tuple(scene_shape[:2]) != (k * rows, k * cols):
        raise InputError(
            f"scene has shape {tuple(scene_shape)}, expected {(rows, cols, 3)} "
            f"or an integer multiple of it such as {(2 * rows, 2 * cols, 3)}"
        )
    return k


def oversampled_shape(setup: Setup, factor: int = SCENE_OVERSAMPLE) -> tuple[int, int]:
    """The scene shape with ``factor`` × ``factor`` pixels per reconstruction patch."""
    return (setup.scene.shape[0] * factor, setup.scene.shape[1] * factor)


def reference_scene(scene: NDArray, setup: Setup) -> NDArray[np.float64]:
    """The ground truth a reconstruction is compared with: ``scene`` area-averaged
    onto the setup's scene grid, (rows, cols, 3) (the scene itself when already there)."""
    scene = np.asarray(scene, dtype=np.float64)
    if scene.shape[:2] == setup.scene.shape:
        return scene
    return resize_area(scene, setup.scene.shape)


def draw_builtin_scene(
    name: str, setup: Setup, *, oversample: int = SCENE_OVERSAMPLE
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Built-in scene ``name`` drawn with ``oversample`` × ``oversample`` pixels per
    reconstruction patch, and its ground truth (:func:`reference_scene`)."""
    drawn = builtin_scene(name, oversampled_shape(setup, oversample))
    return drawn, reference_scene(drawn, setup)


def fine_setup(setup: Setup, model: CaptureModel, scene_shape: tuple[int, int]) -> Setup:
    """The setup the simulator renders with: the scene grid ``scene_shape`` (k × the
    setup's) with ``subsamples·fine/k`` samples per pixel axis, the same density per
    metre as ``fine`` × the setup's subsamples per patch."""
    k = scene_factor(setup, scene_shape)
    per_patch = setup.scene.subsamples * model.fine
    if per_patch % k:
        raise InputError(
            f"the scene's {k} pixels per patch axis must divide the simulator's "
            f"{per_patch} samples per patch axis (subsamples × fine)"
        )
    return setup.with_scene_shape(scene_shape).with_subsamples(per_patch // k)


def fine_transport(
    setup: Setup,
    position: Sequence[float],
    model: CaptureModel,
    *,
    scene_shape: tuple[int, int] | None = None,
) -> NDArray:
    """A at the simulator's finer sampling, shape (M, N'), float64.

    N' is the pixel count of ``scene_shape`` (default: the setup's scene
    shape). With ``wall_oversample`` k > 1 each row is the mean of k² point
    measurements at the centres of the k × k sub-pixels of its wall pixel,
    computed one sub-pixel offset at a time (memory: two (M, N') arrays).
    """
    shape = setup.scene.shape if scene_shape is None else (scene_shape[0], scene_shape[1])
    render = fine_setup(setup, model, shape)
    k = model.wall_oversample
    wall = render.wall
    width = (wall.x_range[1] - wall.x_range[0]) / wall.shape[1]
    height = (wall.z_range[1] - wall.z_range[0]) / wall.shape[0]
    offsets = (np.arange(k) + 0.5) / k - 0.5  # sub-pixel centres, in pixels
    total = np.zeros((wall.size, render.scene.size))
    for fx in offsets:
        for fz in offsets:
            shifted = dataclasses.replace(
                wall,
                x_range=(wall.x_range[0] + fx * width, wall.x_range[1] + fx * width),
                z_range=(wall.z_range[0] + fz * height, wall.z_range[1] + fz * height),
            )
            model_at = TransportModel(
                dataclasses.replace(render, wall=shifted), visibility=model.visibility
            )
            total += model_at.matrix(position)
    total /= k * k
    return total


def simulate_capture(
    setup: Setup,
    scene: NDArray,
    position: Sequence[float],
    *,
    model: CaptureModel | None = None,
    seed: int | None = None,
    transport: NDArray | None = None,
    wall_gain: NDArray | None = None,
    extra_signal: NDArray | Callable[[NDArray], NDArray] | None = None,
) -> NDArray[np.float32]:
    """Render a noisy measurement of ``scene`` with the occluder at ``position``.

    Parameters
    ----------
    setup : Setup
    scene : ndarray, shape (k·rows, k·cols, 3)
        Linear scene radiance in scene-image orientation at the setup's scene
        shape (k = 1) or at an integer multiple k of it (k × k pixels per
        reconstruction patch; compare reconstructions with
        :func:`reference_scene`).
    position : (x, y, z)
        Occluder anchor, metres.
    model : CaptureModel, optional
    seed : int, optional
        Seed of the noise generator.
    transport : ndarray, optional
        A precomputed fine transport matrix (M, N') to reuse across captures
        (:func:`fine_transport` with the scene's shape).
    wall_gain : ndarray, optional
        Dimensionless gain G, shape (wall_rows, wall_cols) or (wall_rows,
        wall_cols, 3), multiplying the noiseless signal (ambient included)
        before the noise is drawn.
    extra_signal : ndarray or callable, optional
        A term e added to the noiseless signal (ambient included) before
        ``wall_gain`` and the noise, in the units of A f: an array of shape
        (wall_rows, wall_cols, 3), or a function of the signal s (that shape,
        float64) returning one.

    Returns
    -------
    ndarray, shape (wall_rows, wall_cols, 3), float32
    """
    model = model or CaptureModel()
    scene = np.asarray(scene, dtype=np.float64)
    if scene.ndim != 3 or scene.shape[2] != 3:
        raise InputError(f"scene has shape {scene.shape}, expected (rows, cols, 3)")
    scene_factor(setup, scene.shape)
    if model.photons <= 0 or model.read_noise < 0 or model.ambient < 0:
        raise InputError("photons must be positive; read noise and ambient non-negative")
    check_occluder_position(setup, position)
    if transport is None:
        a = fine_transport(setup, position, model, scene_shape=scene.shape[:2])
    else:
        a = transport
        if a.shape != (setup.wall.size, scene.shape[0] * scene.shape[1]):
            raise InputError(
                f"transport has shape {a.shape}, expected "
                f"{(setup.wall.size, scene.shape[0] * scene.shape[1])} for this scene"
            )
    signal = a @ scene.reshape(-1, 3)  # (M, 3)
    rows, cols = setup.wall.shape
    if model.ambient > 0:
        pattern = ambient_pattern(setup, model.ambient_tilt).reshape(-1, 1)
        signal = signal + model.ambient * signal.mean(axis=0, keepdims=True) * pattern
    if extra_signal is not None or wall_gain is not None:
        signal = _perturb(signal.reshape(rows, cols, 3), wall_gain, extra_signal).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    peak = float(signal.max())
    if peak <= 0:
        raise InputError("the scene sends no light to the wall (all-black scene?)")
    if np.isfinite(model.photons):
        gain = model.photons / peak
        electrons = rng.poisson(signal * gain).astype(np.float64)
        if model.read_noise > 0:
            electrons += rng.normal(0.0, model.read_noise, size=electrons.shape)
        signal = electrons / gain
    return signal.reshape(rows, cols, 3).astype(np.float32)


def _perturb(
    signal: NDArray,
    wall_gain: NDArray | None,
    extra_signal: NDArray | Callable[[NDArray], NDArray] | None,
) -> NDArray[np.float64]:
    """s + e(s), then G ⊙ s, on the (rows, cols, 3) noiseless signal."""
    shape = signal.shape
    if extra_signal is not None:
        extra = extra_signal(signal.copy()) if callable(extra_signal) else extra_signal
        extra = np.asarray(extra, dtype=np.float64)
        if extra.shape != shape:
            raise InputError(f"extra_signal has shape {extra.shape}, expected {shape}")
        signal = signal + extra
    if wall_gain is not None:
        gain = np.asarray(wall_gain, dtype=np.float64)
        if gain.shape == shape[:2]:
            gain = gain[:, :, None]
        if gain.shape not in (shape, (*shape[:2], 1)):
            raise InputError(f"wall_gain has shape {gain.shape}, expected {shape[:2]} or {shape}")
        signal = signal * gain
    if not np.all(np.isfinite(signal)):
        raise InputError("the perturbed signal is not finite")
    return signal
