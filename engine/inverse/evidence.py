"""The evidence of an occluder position: the likelihood with the hidden scene integrated out.

Model, per colour channel c, on a wall grid of M = rows × cols pixels and a
scene grid of N patches:

.. math::

    y_c = A(p)\\, g_c + b_c + n_c, \\qquad
    n_c \\sim \\mathcal N(0, \\sigma_c^2 I), \\qquad
    g_c \\sim \\mathcal N(m_c \\mathbf 1, s_c^2 Q^{-1}),

- n_c the pixel noise, σ_c estimated from the measurement alone
  (:func:`periscope.engine.inverse.noise.estimate_noise_sigma`);
- b_c the room light: a constant per wall column (what the vertical
  difference of equation 7 removes) plus z, x·z and z² over the wall (what
  the projector after it removes, a plane of the differenced light), with a
  flat prior. It is projected out orthogonally, d_c = Π y_c and
  B = Π A(p), which is the statistically right form of the pipeline's
  P D_v for white pixel noise;
- g_c the scene: a Gaussian Markov random field with precision
  Q = ∇ᵀ∇ + ε I on the patch grid (forward differences, Neumann edges),
  correlated over about ε^{-1/2} patches.

Integrating g_c out, d_c ~ N(m_c B1, Σ_c) with Σ_c = σ_c² I + s_c² B Q⁻¹ Bᵀ,
and with α_c = σ_c²/s_c² and H_c = BᵀB + α_c Q (Woodbury)

.. math::

    -2 \\log p(d_c \\mid p) = \\frac{\\lVert r \\rVert^2 - (B^T r)^T H_c^{-1} B^T r}{\\sigma_c^2}
    + \\log\\det H_c - N \\log \\alpha_c - \\log\\det Q + \\text{const},
    \\qquad r = d_c - m_c B \\mathbf 1,

m_c at its most likely value (closed form). α_c (the scene's
signal-to-noise) is set once by maximizing the evidence at a reference
position (:meth:`SceneEvidence.calibrate`, type-II maximum likelihood) and
held fixed, so that positions are compared under one prior.

Why the evidence rather than the fit of one regularized image: the
criterion of stage 3 (:func:`periscope.engine.localize.polish_by_tv_fit`)
plugs in one TV reconstruction and corrects its optimism by a Monte-Carlo
Stein term; both are biased by the scene's detail that the fit cannot
follow, by 0.1–1 % of the misfit, which is the size of the differences
between its neighbouring basins a millimetre apart. The evidence weighs
every scene the prior allows, its complexity penalty (the log-determinant)
is exact, and it needs no random probes. Non-negativity is not imposed:
the prior only has to rank positions, not produce the image.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.linalg.blas
import scipy.optimize
import scipy.sparse
from numpy.typing import NDArray
from periscope.engine.inverse.noise import estimate_noise_sigma

#: Largest change of −2 log p (dimensionless) that a single-precision Gram may make
#: at the calibrating position before the evidence falls back to double
#: precision (a change of 1 is a likelihood ratio of e^{1/2}).
SINGLE_PRECISION_TOLERANCE = 0.05


def room_light_basis(wall_shape: tuple[int, int]) -> NDArray[np.float64]:
    """Orthonormal basis (M, cols + 3) of the room light on a wall grid, rows × cols.

    A constant per column, then z, x·z and z² (x, z in [−1, 1] across the
    wall), flattened row-major as the wall's pixels are.
    """
    rows, cols = wall_shape
    z, x = np.meshgrid(np.linspace(-1, 1, rows), np.linspace(-1, 1, cols), indexing="ij")
    columns = np.zeros((rows * cols, cols))
    columns[np.arange(rows * cols), np.tile(np.arange(cols), rows)] = 1.0
    basis = np.column_stack([columns, z.ravel(), (x * z).ravel(), (z * z).ravel()])
    q, _ = np.linalg.qr(basis)
    return q


def smoothness_precision(scene_shape: tuple[int, int], epsilon: float) -> NDArray[np.float64]:
    """Q = ∇ᵀ∇ + ε I (N, N) on the scene grid: forward differences, Neumann edges."""
    rows, cols = scene_shape

    def laplacian_1d(n: int) -> NDArray[np.float64]:
        d = np.diff(np.eye(n), axis=0)
        return d.T @ d

    lap = np.kron(laplacian_1d(rows), np.eye(cols)) + np.kron(np.eye(rows), laplacian_1d(cols))
    return lap + epsilon * np.eye(rows * cols)


class SceneEvidence:
    """−2 log p(d | p) (up to a constant) for transport matrices on one pair of grids.

    Parameters
    ----------
    measurement : ndarray, (rows, cols, C)
        The wall image on the grid of the transport matrices that will be
        passed in (rows × cols wall pixels), linear.
    scene_shape : (rows, cols)
        The scene grid of those matrices.
    smoothness : float
        ε of the prior's precision (dimensionless, per patch²).
    noise : ndarray (C,), optional
        Pixel noise σ_c in the measurement's units; estimated if omitted.
    single_precision_gram : bool
        Form BᵀB of :meth:`value` in single precision (half the time of
        double). Safe because the quadratic term is evaluated as the
        minimum it is (see :meth:`value`), whose error is second order in
        the solution's, unless α is so small that H is as ill-conditioned as
        the Gram's rounding: :meth:`calibrate` compares both precisions at
        its position and keeps double where they differ by more than
        :data:`SINGLE_PRECISION_TOLERANCE`, and a failed factorization
        falls back to double. ``False`` forms it in double (the tests'
        reference).
    """

    def __init__(
        self,
        measurement: NDArray,
        scene_shape: tuple[int, int],
        *,
        smoothness: float = 0.1,
        noise: NDArray | None = None,
        single_precision_gram: bool = True,
    ) -> None:
        y = np.asarray(measurement, dtype=np.float64)
        self.wall_shape = (y.shape[0], y.shape[1])
        # the basis's first cols vectors span the per-column constants (projected
        # out as column means); the last three are orthogonal to them
        self._planes = room_light_basis(self.wall_shape)[:, self.wall_shape[1] :]
        self.data = self._project(y.reshape(-1, y.shape[2]))
        self.noise = estimate_noise_sigma(y) if noise is None else np.asarray(noise, float)
        self.precision = smoothness_precision(scene_shape, smoothness)
        self._logdet_q = float(np.linalg.slogdet(self.precision)[1])
        # Q's nonzeros in its upper triangle, as flat column-major indices, and Q
        # itself sparse: what adding α Q to a Gram and hᵀ Q h need
        upper_rows, upper_cols = np.nonzero(np.triu(self.precision))
        self._q_flat = upper_rows + upper_cols * self.precision.shape[0]
        self._q_values = self.precision[upper_rows, upper_cols]
        self._q_sparse = scipy.sparse.csr_array(self.precision)
        self.alpha: NDArray[np.float64] | None = None
        self.single_precision_gram = single_precision_gram
        #: (value, misfit) at the matrix of the last :meth:`calibrate`, in the
        #: precision kept (None until then, and without a single-precision Gram)
        self.at_calibration: tuple[float, NDArray[np.float64]] | None = None

    def _project(self, a: NDArray, dtype: type = np.float64) -> NDArray:
        """Π a for a (M, k): a with its room light (:func:`room_light_basis`) removed.

        In ``dtype``: float32 for A as the kernel gives it, where the Gram is
        single precision (half the bytes of every pass, and the Gram needs no
        conversion); the column means are accumulated in double either way,
        so a float32 result differs from the double one by the rounding of
        an entry, the size of A's own.
        """
        rows, cols = self.wall_shape
        cube = np.asarray(a).reshape(rows, cols, -1)
        means = cube.mean(axis=0, dtype=np.float64, keepdims=True).astype(dtype)
        # one fresh array (for A, 6,552 × 2,088 in float64, 109 MB, each costs a
        # pass of page faults), then updated in place
        b = np.subtract(cube, means, dtype=dtype).reshape(rows * cols, -1)
        planes: NDArray = self._planes.astype(dtype, copy=False)
        gemm = scipy.linalg.blas.sgemm if dtype == np.float32 else scipy.linalg.blas.dgemm
        # bᵀ (Fortran-ordered: no copy, updated in place) −= (bᵀ planes) planesᵀ
        coefficients = gemm(1.0, b.T, planes)
        updated = gemm(-1.0, coefficients, planes.T, beta=1.0, c=b.T, overwrite_c=True)
        return np.asarray(updated.T)

    def _gram(self, b: NDArray) -> NDArray[np.float64]:
        """BᵀB by the symmetric rank-k update (half a general product's work)."""
        upper = scipy.linalg.blas.dsyrk(1.0, b.T)  # bᵀ is Fortran-ordered: no copy
        return np.asarray(np.triu(upper) + np.triu(upper, 1).T)

    def _gram_upper(self, b: NDArray) -> NDArray[np.float64]:
        """BᵀB in double, only its upper triangle valid (what the Cholesky reads).

        Formed in single precision where ``single_precision_gram`` is set:
        A itself comes from the kernel in single precision, so the Gram's
        rounding is of the size of its input's.
        """
        if not self.single_precision_gram:
            b64 = np.asarray(b, dtype=np.float64)
            return np.asarray(scipy.linalg.blas.dsyrk(1.0, b64.T), dtype=np.float64)
        b32 = np.asarray(b, dtype=np.float32)
        return np.asarray(scipy.linalg.blas.ssyrk(1.0, b32.T), dtype=np.float64)

    def calibrate(self, a: NDArray) -> NDArray[np.float64]:
        """Set each channel's α_c = σ_c²/s_c² to its most likely value at A and return them.

        The generalized eigenpairs BᵀB w_i = λ_i Q w_i (w_iᵀ Q w_j = δ_ij)
        make the evidence a cheap function of α: −2 log p = [‖r‖² −
        Σ t_i²/(λ_i + α)]/σ² + Σ log(1 + λ_i/α), t_i = w_iᵀ Bᵀ r. It is
        minimized over log α on a grid of 10⁻¹² … 10⁶ times the largest λ_i
        and then by a bounded line search around the grid's best.
        """
        b = self._project(a)
        gram = self._gram(b)
        # W with WᵀQW = I and WᵀBᵀBW = Λ: W = Q^{-1/2} V, so t = Wᵀ Bᵀ r
        lam, w = scipy.linalg.eigh(gram, self.precision)
        lam = np.clip(lam, 0.0, None)
        top = float(lam[-1])
        tb = w.T @ gram.sum(axis=1)
        b1 = b.sum(axis=1)
        b1b1 = b1 @ b1
        alphas = []
        for c in range(self.data.shape[1]):
            d = self.data[:, c]
            td = w.T @ (b.T @ d)
            s2 = float(self.noise[c]) ** 2
            dd, b1d = float(d @ d), float(b1 @ d)

            def value(
                log_alpha: float, td: NDArray = td, s2: float = s2, dd: float = dd, b1d: float = b1d
            ) -> float:
                alpha = top * np.exp(log_alpha)
                w = 1.0 / (lam + alpha)
                m = (b1d - np.sum(td * tb * w)) / (b1b1 - np.sum(tb * tb * w))
                rr = dd - 2.0 * m * b1d + m * m * b1b1
                quad = rr - np.sum((td - m * tb) ** 2 * w)
                return float(quad / s2 + np.sum(np.log1p(lam / alpha)))

            grid = np.linspace(-12.0, 6.0, 37) * np.log(10.0)
            k = int(np.argmin([value(g) for g in grid]))
            lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
            best = scipy.optimize.minimize_scalar(value, bounds=(lo, hi), method="bounded")
            alphas.append(top * float(np.exp(best.x)))
        self.alpha = np.array(alphas)
        if self.single_precision_gram:
            # where α is so small that H = BᵀB + αQ is as ill-conditioned as a
            # single-precision Gram's rounding (data that want no prior), the
            # value is formed in double from here on
            # (B and its double-precision Gram are those formed above)
            single = self._evaluate_projected(b, self._gram_upper(b))
            double = self._evaluate_projected(b, gram)
            self.single_precision_gram = bool(
                np.isfinite(single[0]) and abs(single[0] - double[0]) <= SINGLE_PRECISION_TOLERANCE
            )
            self.at_calibration = single if self.single_precision_gram else double
        return self.alpha

    def value(self, a: NDArray) -> float:
        """−2 log p(d | A), summed over channels, at the calibrated α (+ a constant).

        One Cholesky factorization of H_c = BᵀB + α_c Q per channel. The
        quadratic term is evaluated as the minimum it is,

        .. math::

            \\lVert r \\rVert^2 - (B^T r)^T H_c^{-1} B^T r
            = \\min_{m, h} \\lVert d_c - m B \\mathbf 1 - B h \\rVert^2 + \\alpha_c h^T Q h,

        at the minimizer (m̂, ĥ) that the factorization gives: the residual
        is formed in double precision from B, so an error δ in (m̂, ĥ) (from
        a single-precision Gram) changes the value by O(δ²) only, where the
        difference of the left-hand side would lose ‖d‖²/σ² ≈ 10⁹ of its
        digits at a million photo-electrons.
        """
        return self._evaluate(a)[0]

    def misfit(self, a: NDArray) -> NDArray[np.float64]:
        """χ²_c/ν of the posterior-mean fit at A, per channel (dimensionless).

        .. math::

            \\chi^2_c = \\lVert d_c - B \\hat g_c \\rVert^2 / \\sigma_c^2, \\qquad
            \\hat g_c = m_c \\mathbf 1 + H_c^{-1} B^T (d_c - m_c B \\mathbf 1),

        ν = M − cols − 3, the pixels less the room light's basis. About 1
        (a little above: σ̂ and the model are not exact; 1.03–1.3 on the
        benchmark's scenes at the truth) when the scene grid can hold what
        the wall shows, well above when the scene has detail its patches
        cannot represent (3.1 on the rocket photograph at 1e6 photons).
        """
        return self._evaluate(a)[1]

    def value_and_misfit(self, a: NDArray) -> tuple[float, NDArray[np.float64]]:
        """:meth:`value` and :meth:`misfit` at A from one factorization per channel."""
        return self._evaluate(a)

    def _evaluate(self, a: NDArray) -> tuple[float, NDArray[np.float64]]:
        if self.alpha is None:
            self.calibrate(a)
        single = self.single_precision_gram and np.asarray(a).dtype == np.float32
        b = self._project(a, np.float32 if single else np.float64)
        return self._evaluate_projected(b, self._gram_upper(b))

    def _evaluate_projected(self, b: NDArray, upper: NDArray) -> tuple[float, NDArray[np.float64]]:
        """(−2 log p, χ²/ν per channel) from B = ΠA and BᵀB (its upper triangle)."""
        assert self.alpha is not None
        blas = scipy.linalg.blas
        # every product here goes through scipy's BLAS: a second library's thread
        # pool spinning beside the first costs more than the threads gain
        n = upper.shape[0]
        channels = self.data.shape[1]
        # the products with B in double (a single-precision B's entries exactly)
        b = np.asarray(b, dtype=np.float64)
        b1 = b.sum(axis=1)
        # Bᵀ [d, B1] in one pass over B (bᵀ is Fortran-ordered: no copy); the
        # Gram's row sums Bᵀ(B1) in double, from B itself
        rhs = blas.dgemm(1.0, b.T, np.asfortranarray(np.column_stack([self.data, b1])))
        bd, g1 = rhs[:, :channels], rhs[:, channels]
        work = np.empty((n, n), dtype=np.float64, order="F")
        flat = work.reshape(-1, order="F")
        scenes = np.empty((n, channels), dtype=np.float64, order="F")
        means = np.empty(channels)
        logdets = np.empty(channels)
        for c in range(channels):
            alpha = float(self.alpha[c])
            np.copyto(work, upper)
            flat[self._q_flat] += alpha * self._q_values
            try:
                # the upper triangle is all that the factorization reads
                factor = scipy.linalg.cho_factor(
                    work, lower=False, overwrite_a=True, check_finite=False
                )
            except np.linalg.LinAlgError:
                if self.single_precision_gram:
                    # the single-precision Gram's rounding outweighs α Q: in double
                    self.single_precision_gram = False
                    return self._evaluate_projected(b, self._gram_upper(b))
                return float("inf"), np.full(channels, np.inf)
            u, v = scipy.linalg.cho_solve(factor, np.column_stack([bd[:, c], g1])).T
            one_bd = float(bd[:, c].sum())
            means[c] = (one_bd - g1 @ u) / (g1.sum() - g1 @ v)
            scenes[:, c] = u - means[c] * v
            logdets[c] = 2.0 * np.log(np.diag(factor[0])).sum() - n * np.log(alpha) - self._logdet_q
        # B [ĥ_c] in one pass over B
        fits = blas.dgemm(1.0, b.T, scenes, trans_a=True)
        residual = self.data - b1[:, None] * means[None, :] - fits
        rr = np.einsum("ij,ij->j", residual, residual)
        prior = np.einsum("ij,ij->j", scenes, self._q_sparse @ scenes)
        s2 = self.noise.astype(np.float64) ** 2
        total = float(np.sum((rr + self.alpha * prior) / s2 + logdets))
        return total, rr / s2 / self.misfit_dof

    @property
    def misfit_dof(self) -> int:
        """ν of :meth:`misfit`: the wall pixels less the room light's basis."""
        return int(self.data.shape[0] - self.wall_shape[1] - self._planes.shape[1])
