"""Model-free noise level of a measurement image.

Immerkær's estimator (Fast noise variance estimation, Computer Vision and
Image Understanding 64:300, 1996): the image convolved with the difference of
two discrete Laplacians,

.. math::

    N = \\begin{pmatrix} 1 & -2 & 1 \\\\ -2 & 4 & -2 \\\\ 1 & -2 & 1 \\end{pmatrix},
    \\qquad
    \\hat\\sigma = \\sqrt{\\pi/2}\\; \\frac{1}{6 (H - 2)(W - 2)} \\sum \\lvert I * N \\rvert,

annihilates constant, linear and bilinear structure, and for independent
Gaussian noise of standard deviation σ, E|I * N| = 6σ·√(2/π) (N's squared
entries sum to 36). The soft shadows on the wall are smooth at the
resolutions the search uses, so what survives N is the noise.

Why not the least-squares residual of the model fit: it also holds what the
model cannot fit. On finer-model simulations (mushroom, 1e6 photo-electrons,
63 × 63 wall) it overestimated σ by 11–22 %, by 30–36 % under 20 %
vignetting, where this estimator stayed within 3 % of the noise measured
from two captures with different seeds. Why not scikit-image's
``estimate_sigma``: it needs PyWavelets for a wavelet-domain median of the
same kind, a dependency for four lines.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def estimate_noise_sigma(image: NDArray) -> NDArray[np.float64]:
    """Standard deviation of independent pixel noise, per channel, in the image's units.

    Parameters
    ----------
    image : ndarray, (rows, cols) or (rows, cols, channels)
        At least 3 × 3 pixels.

    Returns
    -------
    ndarray, (channels,)
        σ̂ per channel (one value for a 2-D image).
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[0] < 3 or img.shape[1] < 3:
        raise ValueError(f"need an image of at least 3 x 3 pixels, got shape {image.shape}")
    # I * N by separable second differences: N = d2ᵀ d2 with d2 = (1, −2, 1)
    rows = img[:-2] - 2.0 * img[1:-1] + img[2:]
    both = rows[:, :-2] - 2.0 * rows[:, 1:-1] + rows[:, 2:]
    return np.sqrt(np.pi / 2.0) * np.abs(both).mean(axis=(0, 1)) / 6.0
