"""Simulated captures: what the camera would record for a known hidden scene.

The simulator uses a *finer and different* discretization than the
reconstruction (no inverse crime): ``fine`` times more samples (cells) per
patch axis and ``wall_oversample``² points per wall pixel averaged (the
camera integrates over each block of sensor pixels, the reconstruction
takes the pixel centre).

Measurement model, per colour channel c and wall pixel m::

    s_mc = (A_fine f_c)_m + b_mc
    y_mc = [Poisson(k s_mc) + Normal(0, σ_read²)] / k,  k = photons / max(s)

with b a smooth ambient term ``ambient · mean(A f_c) · (1 + t_x u + t_z v)``
(u, v ∈ [−1, 1] across the wall: a tilt). y is in the units of A f (the
peak pixel collects ``photons`` photo-electrons).

Two optional hooks perturb the noiseless signal before the noise is drawn
(used by :mod:`periscope.engine.mismatch` to simulate model mismatch)::

    s ← s + e(s)        (``extra_signal``: e.g. a weak second bounce)
    s ← G ⊙ s           (``wall_gain``: e.g. wall albedo, camera vignetting)

Without them the capture is exactly the one above.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from periscope.engine.errors import InputError
from periscope.engine.setup import Setup, check_occluder_position
from periscope.engine.transport import TransportModel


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
    visibility : {"auto", "rays", "area"}
        The transport kernel of the fine model (:class:`TransportModel`).
    """

    photons: float = 1e6
    read_noise: float = 0.0
    ambient: float = 0.0
    ambient_tilt: tuple[float, float] = (0.3, -0.2)
    fine: int = 2
    wall_oversample: int = 2
    visibility: str = "auto"


def fine_transport(setup: Setup, position: Sequence[float], model: CaptureModel) -> NDArray:
    """A at the simulator's finer sampling, shape (M, N), float64."""
    fine_setup = setup.with_subsamples(setup.scene.subsamples * model.fine)
    k = model.wall_oversample
    if k > 1:
        rows, cols = setup.wall.shape
        big = fine_setup.with_wall_shape((rows * k, cols * k))
        a = TransportModel(big, visibility=model.visibility).matrix(position)
        a = a.reshape(rows, k, cols, k, -1).astype(np.float64).mean(axis=(1, 3))
        return a.reshape(rows * cols, -1)
    a = TransportModel(fine_setup, visibility=model.visibility).matrix(position)
    return a.astype(np.float64)


def ambient_pattern(setup: Setup, tilt: tuple[float, float]) -> NDArray[np.float64]:
    """Smooth background shape on the wall grid, (rows, cols), mean 1."""
    rows, cols = setup.wall.shape
    v, u = np.meshgrid(np.linspace(1, -1, rows), np.linspace(-1, 1, cols), indexing="ij")
    pattern = 1.0 + tilt[0] * u + tilt[1] * v
    return pattern / pattern.mean()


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
    scene : ndarray, shape (rows, cols, 3)
        Linear scene radiance in scene-image orientation at the setup's scene shape.
    position : (x, y, z)
        Occluder anchor, metres.
    model : CaptureModel, optional
    seed : int, optional
        Seed of the noise generator.
    transport : ndarray, optional
        A precomputed fine transport matrix (M, N) to reuse across captures.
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
    if scene.shape != (*setup.scene.shape, 3):
        raise InputError(f"scene has shape {scene.shape}, expected {(*setup.scene.shape, 3)}")
    if model.photons <= 0 or model.read_noise < 0 or model.ambient < 0:
        raise InputError("photons must be positive; read noise and ambient non-negative")
    check_occluder_position(setup, position)
    a = transport if transport is not None else fine_transport(setup, position, model)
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
