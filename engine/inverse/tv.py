"""TV-regularized, non-negative least squares by FISTA (Beck & Teboulle 2009).

Solves, for one colour channel,

.. math::

    \\min_{g \\ge 0} \\; \\lVert B g - d \\rVert_2^2 + \\lambda \\, \\mathrm{TV}(g),
    \\qquad \\mathrm{TV}(g) = \\sum_{r,c} \\lvert (\\nabla g)_{r,c} \\rvert_2

(isotropic TV, :func:`periscope.engine.inverse.operators.gradient`), working in the
normal-equation space: the solver receives G = BᵀB (N × N) and h = Bᵀd, so one
iteration costs O(N²) whatever the number of measurements. The proximal step
of λ/L·TV plus the non-negativity constraint is solved by FGP, the fast
gradient projection on the dual (Beck & Teboulle, IEEE TIP 18:2419, 2009),
warm-started from the previous outer iteration. FISTA's momentum is
restarted per problem whenever it points against the proximal-gradient step
(the gradient scheme of O'Donoghue & Candès, Found. Comput. Math. 15:715,
2015), which removes the oscillations that otherwise keep the relative
change above 1e-4 for hundreds of iterations.

Why our own code: scikit-image's ``denoise_tv_chambolle`` has neither the
bound constraint nor a warm start, and PyProximal (LGPL) would add a licence
and a dependency for some thirty lines; the problem here is tiny (N ≈ 10³).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from periscope.engine.inverse.operators import divergence, gradient
from periscope.engine.inverse.tv_device import fista_on_device


@dataclass(frozen=True)
class TVResult:
    """Outcome of :func:`solve_tv_normal` for a batch of B problems."""

    images: NDArray[np.float64]  # (rows, cols, B)
    iterations: int
    converged: bool
    dual: NDArray[np.float64]  # (2, rows, cols, B), for warm starts


def prox_tv_nonneg(
    z: NDArray,
    tau: NDArray | float,
    *,
    n_iter: int = 20,
    dual: NDArray | None = None,
    nonneg: bool = True,
) -> tuple[NDArray, NDArray]:
    """argmin_{f ≥ 0} ½‖f − z‖² + τ·TV(f) by FGP, for images (rows, cols[, B]).

    ``tau`` is a scalar or one value per batch column (shape (B,)); returns
    (f, dual) with the dual of shape (2, *z.shape) for warm starts.
    """
    tau = np.broadcast_to(np.asarray(tau, dtype=np.float64), z.shape[2:])
    p = np.zeros((2, *z.shape)) if dual is None else dual.copy()
    q = p.copy()
    t = 1.0
    step = np.divide(1.0, 8.0 * tau, out=np.zeros_like(tau), where=tau > 0)
    for _ in range(n_iter):
        f = z + tau * divergence(q)
        if nonneg:
            np.maximum(f, 0.0, out=f)
        p_new = q + step * gradient(f)
        norm = np.maximum(1.0, np.sqrt(p_new[0] ** 2 + p_new[1] ** 2))
        p_new /= norm
        t_new = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t * t))
        q = p_new + ((t - 1.0) / t_new) * (p_new - p)
        p, t = p_new, t_new
    f = z + tau * divergence(p)
    if nonneg:
        np.maximum(f, 0.0, out=f)
    return f, p


def solve_tv_normal(
    gram: NDArray,
    rhs: NDArray,
    lam: NDArray | float,
    shape: tuple[int, int],
    *,
    lipschitz: float | None = None,
    x0: NDArray | None = None,
    dual0: NDArray | None = None,
    nonneg: bool = True,
    max_iter: int = 400,
    tol: float = 1e-5,
    inner_iter: int = 10,
    backend: str = "auto",
) -> TVResult:
    """FISTA for min_{g≥0} gᵀGg − 2hᵀg + λ TV(g) (= ‖Bg − d‖² + λ TV(g) + const).

    Solves B problems that share G at once (columns of ``rhs``; one λ each),
    so that the cost of an iteration is one matrix product G·X.

    Parameters
    ----------
    gram : ndarray, (N, N)
        G = BᵀB, float64 or float32 (then G·X is formed in single precision).
    rhs : ndarray, (N,) or (N, B)
        h = Bᵀd per problem.
    lam : float or ndarray (B,)
        λ ≥ 0 per problem.
    shape : (rows, cols)
        Scene image shape, rows·cols = N.
    lipschitz : float, optional
        Lipschitz constant of the smooth part's gradient, 2·λ_max(G).
    x0, dual0 : optional
        Warm starts: images (N, B) and the FGP dual (2, rows, cols, B).
    max_iter, tol : int, float
        Stop when every column has ‖g_k − g_{k−1}‖ ≤ tol·‖g_k‖, or after
        ``max_iter`` iterations.
    inner_iter : int
        FGP iterations per proximal step (warm-started).
    backend : {"auto", "opencl", "numpy"}
        Where the iterations run: on the OpenCL device
        (:func:`periscope.engine.inverse.tv_device.fista_on_device`, G·X always in
        single precision) or in the NumPy loop here, its reference. "auto":
        the device for a float32 G, NumPy for float64 (a float64 G asks for
        double-precision products, and a stopping tolerance below float32's
        resolution could not be met in single).
    """
    if backend not in ("auto", "opencl", "numpy"):
        raise ValueError(f"backend must be 'auto', 'opencl' or 'numpy', got {backend!r}")
    if backend == "auto":
        backend = "opencl" if np.asarray(gram).dtype == np.float32 else "numpy"
    h = np.asarray(rhs, dtype=np.float64)
    single = h.ndim == 1
    h = h[:, None] if single else h
    n, nb = h.shape
    lam_b = np.broadcast_to(np.asarray(lam, dtype=np.float64), (nb,))
    if lipschitz is None:
        lipschitz = 2.0 * float(np.linalg.eigvalsh(gram)[-1])
    x = np.zeros((n, nb)) if x0 is None else np.array(x0, dtype=np.float64).reshape(n, nb)
    if nonneg:
        np.maximum(x, 0.0, out=x)
    if backend == "opencl":
        images, dual_out, iterations, converged = fista_on_device(
            gram,
            h,
            lam_b,
            shape,
            lipschitz,
            x,
            dual0,
            nonneg=nonneg,
            max_iter=max_iter,
            tol=tol,
            inner_iter=inner_iter,
        )
        return TVResult(images.reshape(*shape, nb), iterations, converged, dual_out)
    yk = x.copy()
    # a float32 G (video frames) is multiplied in single precision: a mixed
    # product would convert G to float64 on every iteration (3.5x slower)
    single_precision = gram.dtype == np.float32
    t = np.ones(nb)
    dual = dual0
    converged = False
    iterations = 0
    for iterations in range(1, max_iter + 1):  # noqa: B007 (reported below)
        if single_precision:
            product = (gram @ yk.astype(np.float32)).astype(np.float64)
        else:
            product = gram @ yk
        grad = 2.0 * (product - h)
        z = (yk - grad / lipschitz).reshape(*shape, nb)
        x_img, dual = prox_tv_nonneg(
            z, lam_b / lipschitz, n_iter=inner_iter, dual=dual, nonneg=nonneg
        )
        x_new = x_img.reshape(n, nb)
        step = x_new - x
        # adaptive restart (O'Donoghue & Candès 2015): drop the momentum of a
        # problem whose last step went against its proximal-gradient step
        restart = np.einsum("nb,nb->b", yk - x_new, step) > 0
        t = np.where(restart, 1.0, t)
        t_new = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t * t))
        yk = x_new + ((t - 1.0) / t_new)[None, :] * step
        change = np.linalg.norm(step, axis=0)
        x, t = x_new, t_new
        if np.all(change <= tol * np.maximum(np.linalg.norm(x, axis=0), 1e-30)):
            converged = True
            break
    if dual is None:
        dual = np.zeros((2, *shape, nb))
    return TVResult(x.reshape(*shape, nb), iterations, converged, dual)
