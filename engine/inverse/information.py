"""How precisely the noise lets a measurement fix the occluder: the Cramér–Rao bound.

For a capture of scene f with the occluder anchor at p, the noiseless wall
signal of channel c is

.. math::

    s_c(p) = A(p) f_c + b_c, \\qquad b_c = \\beta_c^{(0)} + \\beta_c^{(x)} u
    + \\beta_c^{(z)} v,

A(p) the light transport on the scene's own pixel grid, b_c a smooth
background plane over the wall coordinates u, v ∈ [−1, 1]. With shot noise
(variance s/g in the signal's units, g photo-electrons per unit: the
brightest pixel receives ``photons``) and read noise of r electrons, the
pixels are independent with variance σ² = s/g + r²/g². When the scene and
the background are unknown as well — the situation of a localization — the
Fisher information of p is the Schur complement

.. math::

    \\mathcal I(p) = \\sum_c J_c^T \\Sigma^{-1/2} (I - P_c) \\Sigma^{-1/2} J_c,
    \\qquad J_c = \\partial s_c / \\partial p,

P_c the orthogonal projector onto the whitened columns of [A(p), 1, u, v],
and any unbiased estimate of p has a covariance of at least 𝓘(p)⁻¹
(Kay, *Fundamentals of Statistical Signal Processing: Estimation Theory*,
1993, §3.7 and §3.9). The part of J_c that a change of the scene can mimic
carries no information: for the flat plate a move of the occluder by
(δx, δz) with the scene moved by (δx, δz)·D/(D − y) leaves every visibility
as it was, so what is left of x comes from the radiometric weights and the
region's edges.

The bound counts noise only. Errors of the inverting model (its patch
discretization, the wall pixels' area, the regularization) come on top; the
benchmark's figures compare the two (``docs/accuracy.md``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray
from periscope.engine.errors import InputError
from periscope.engine.inverse.operators import BackgroundProjector
from periscope.engine.model.ambient import ambient_pattern
from periscope.engine.model.setup import Setup, check_occluder_position
from periscope.engine.model.transport import TransportModel


@dataclass(frozen=True)
class PositionInformation:
    """The Fisher information of the occluder's anchor and the bound it implies.

    Attributes
    ----------
    fisher : ndarray, (3, 3)
        𝓘(p) with the scene and the background unknown, m⁻² (axes x, y, z).
    known_scene_fisher : ndarray, (3, 3)
        The information if the scene and the background were known, m⁻².
    covariance : ndarray, (3, 3)
        𝓘(p)⁻¹, m²: the Cramér–Rao bound of an unbiased estimate.
    standard_deviation : ndarray, (3,)
        √diag(covariance), metres.
    """

    fisher: NDArray[np.float64]
    known_scene_fisher: NDArray[np.float64]
    covariance: NDArray[np.float64]
    standard_deviation: NDArray[np.float64]


def estimate_position_information(
    setup: Setup,
    position: Sequence[float],
    scene: NDArray,
    *,
    photons: float,
    read_noise: float = 0.0,
    ambient: float = 0.0,
    ambient_tilt: tuple[float, float] = (0.3, -0.2),
    step: float = 1e-3,
) -> PositionInformation:
    """Fisher information and Cramér–Rao bound of the anchor ``position`` (module docstring).

    Parameters
    ----------
    setup : Setup
    position : (x, y, z)
        Anchor at which the bound is evaluated, metres.
    scene : ndarray, (k·rows, k·cols, 3)
        Linear scene radiance at the setup's scene shape (k = 1) or k × k
        pixels per patch. Its pixel grid is the unknown scene's basis: the
        finer the grid, the more of J a scene change can mimic.
    photons : float
        Photo-electrons at the brightest wall pixel (as ``CaptureModel``).
    read_noise : float
        Read-noise standard deviation, electrons.
    ambient : float
        Smooth background as a fraction of each channel's mean signal
        (as ``CaptureModel``); its plane is always among the unknowns.
    ambient_tilt : (float, float)
        Relative slope of that background in x and z.
    step : float
        Central-difference step of ∂s/∂p, metres. The flat plate's A(p) is
        continuous in p (exact visible fractions); a mesh's is piecewise
        constant, so keep the step well above its cells' size there.

    Returns
    -------
    PositionInformation

    Notes
    -----
    Cost: seven transport matrices on the scene's grid and, per channel, a
    least-squares projection of three columns onto N + 3 (N scene pixels):
    about a minute for the full-size preset at 2 × 2 pixels per patch.
    """
    scene = np.asarray(scene, dtype=np.float64)
    if scene.ndim != 3 or scene.shape[2] < 1:
        raise InputError(f"scene has shape {scene.shape}, expected (rows, cols, channels)")
    rows, cols = setup.scene.shape
    k = scene.shape[0] // rows
    if k < 1 or scene.shape[:2] != (k * rows, k * cols):
        raise InputError(
            f"scene has shape {scene.shape[:2]}, expected a whole multiple of the "
            f"setup's scene grid {setup.scene.shape}"
        )
    if not photons > 0 or read_noise < 0 or ambient < 0 or not step > 0:
        raise InputError("photons and step must be positive; read noise and ambient non-negative")
    p = np.asarray(position, dtype=np.float64)
    check_occluder_position(setup, p)
    grid = setup.with_scene_shape(scene.shape[:2]).with_subsamples(
        max(1, setup.scene.subsamples // k)
    )
    model = TransportModel(grid)
    f = scene.reshape(-1, scene.shape[2])
    a = model.matrix(tuple(p)).astype(np.float64)
    derivative = np.zeros((3, a.shape[0], f.shape[1]))
    for axis in range(3):
        offset = np.zeros(3)
        offset[axis] = step
        ahead = model.matrix(tuple(p + offset)).astype(np.float64) @ f
        behind = model.matrix(tuple(p - offset)).astype(np.float64) @ f
        derivative[axis] = (ahead - behind) / (2.0 * step)
    # the background plane {1, u, v} on the wall grid, as the inversion removes it
    plane = BackgroundProjector(setup.wall.shape).basis
    signal = a @ f
    if ambient > 0:  # the simulator's background (simulate_capture)
        pattern = ambient_pattern(setup, ambient_tilt).reshape(-1, 1)
        signal = signal + ambient * signal.mean(axis=0, keepdims=True) * pattern
    peak = float(signal.max())
    if not peak > 0:
        raise InputError("the scene sends no light to the wall (all-black scene?)")
    gain = photons / peak  # photo-electrons per unit of signal
    variance = np.maximum(signal, 0.0) / gain + (read_noise / gain) ** 2
    if np.any(variance <= 0):
        raise InputError("some wall pixels receive no light and no read noise: σ = 0")
    nuisance = np.hstack([a, plane])
    fisher = np.zeros((3, 3))
    known = np.zeros((3, 3))
    for c in range(f.shape[1]):
        w = 1.0 / np.sqrt(variance[:, c])
        jac = derivative[:, :, c].T * w[:, None]  # (M, 3), whitened
        basis = nuisance * w[:, None]
        coef = scipy.linalg.lstsq(basis, jac, lapack_driver="gelsy", check_finite=False)[0]
        fisher += jac.T @ (jac - basis @ coef)
        known += jac.T @ jac
    fisher = 0.5 * (fisher + fisher.T)
    covariance = np.asarray(np.linalg.inv(fisher), dtype=np.float64)
    return PositionInformation(
        fisher=fisher,
        known_scene_fisher=known,
        covariance=covariance,
        standard_deviation=np.sqrt(np.diag(covariance)),
    )
