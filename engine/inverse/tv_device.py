"""FISTA for the TV-regularized fit, run on the OpenCL device.

:func:`periscope.engine.inverse.tv.solve_tv_normal` states the problem and the
scheme; its NumPy loop is the reference this path is tested against. An
iteration is three kernel launches and no host round trip:
``kernels/tv_gram_product.cl`` forms G·Y (single precision, as the host's
product), ``kernels/tv_fista_step.cl`` does everything else of the
iteration — the gradient step, the FGP iterations of the proximal step, the
restart test, the momentum, the stopping test's two norms — one work-group
per problem, and ``kernels/tv_converged.cl`` applies the stopping test and
sets a flag after which queued iterations do nothing. The host queues
:data:`ITERATIONS_PER_READ` iterations between two reads of the flag.

Why: on this project's 2-core CPU an iteration of the NumPy loop (N = 1,044,
three problems) is a single-threaded BLAS product of 0.4–0.57 ms and about
a hundred small array operations of another 0.45 ms; on PoCL's CPU device
the three kernels take about 0.3 ms and use both cores.

In double precision where the device has it (``cl_khr_fp64``; G·Y is always
single), else single.
"""

from __future__ import annotations

import numpy as np
import pyopencl as cl
from numpy.typing import NDArray
from periscope.engine.model.opencl import build_program, get_state

#: Work-items per problem in the step kernel on a GPU.
GPU_LOCAL_SIZE = 64
#: The same on a CPU device: one item per group leaves PoCL no work-item
#: loop to run around the kernel's barriers (1.3-1.4x faster than 8 or 64).
CPU_LOCAL_SIZE = 1
#: Work-items per work-group of the product kernel (eight pixels each).
PRODUCT_LOCAL_SIZE = 4
#: Iterations queued between two reads of the stopping flag.
ITERATIONS_PER_READ = 8


def fista_on_device(
    gram: NDArray,
    rhs: NDArray,
    lam: NDArray,
    shape: tuple[int, int],
    lipschitz: float,
    x: NDArray,
    dual: NDArray | None,
    *,
    nonneg: bool,
    max_iter: int,
    tol: float,
    inner_iter: int,
) -> tuple[NDArray[np.float64], NDArray[np.float64], int, bool]:
    """Run FISTA iterations from ``x`` (N, B) until the stopping test or ``max_iter``.

    Parameters are those of :func:`periscope.engine.inverse.tv.solve_tv_normal`
    after its checks: ``rhs`` (N, B) float64, ``lam`` (B,), ``x`` the
    (projected) starting images (N, B), ``dual`` the FGP dual (2, rows,
    cols, B) or None.

    Returns
    -------
    images : ndarray (N, B), float64
    dual : ndarray (2, rows, cols, B), float64
    iterations : int
    converged : bool
    """
    state = get_state()
    real = np.float64 if state.has_fp64 else np.float32
    precision = {"REAL_DOUBLE": int(state.has_fp64)}
    on_cpu = bool(state.device.type & cl.device_type.CPU)
    local = min(CPU_LOCAL_SIZE if on_cpu else GPU_LOCAL_SIZE, state.device.max_work_group_size)
    step_kernel = cl.Kernel(
        build_program(
            "tv_fista_step",
            {
                "ROWS": int(shape[0]),
                "COLS": int(shape[1]),
                "NINNER": int(inner_iter),
                "GROUP": local,
                **precision,
            },
        ),
        "tv_fista_step",
    )
    product_kernel = cl.Kernel(build_program("tv_gram_product", precision), "tv_gram_product")
    test_kernel = cl.Kernel(build_program("tv_converged", precision), "tv_converged")
    n, nb = rhs.shape
    blocks = (nb + 3) // 4
    words = (n + 7) // 8
    ctx, queue = state.context, state.solver_queue
    mf = cl.mem_flags
    # the kernels hold no references to their buffers: ``keep`` does
    keep: list[cl.Buffer] = []

    def upload(a: NDArray, dtype=real) -> cl.Buffer:
        host = np.ascontiguousarray(a, dtype=dtype)
        keep.append(cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=host))
        return keep[-1]

    def scratch(count: int) -> cl.Buffer:
        keep.append(cl.Buffer(ctx, mf.READ_WRITE, size=count * np.dtype(real).itemsize))
        return keep[-1]

    padded = np.zeros((n, 8 * words), dtype=np.float32)
    padded[:, :n] = gram
    lanes = np.zeros((blocks * 4, n), dtype=np.float32)
    lanes[:nb] = x.T
    gram_buf = upload(padded, np.float32)
    y4_buf = upload(lanes.reshape(blocks, 4, n).transpose(0, 2, 1), np.float32)
    state_host = np.zeros(2, dtype=np.int32)
    state_buf = upload(state_host, np.int32)
    product_buf = scratch(n * nb)
    stats_buf = scratch(2 * nb)
    # problem-major on the device: work-groups on different cores then never
    # write to one cache line
    x_major = np.ascontiguousarray(x.T, dtype=real)
    x_buf = upload(x_major)
    dual_buf = upload(
        np.zeros((nb, 2, n)) if dual is None else dual.reshape(2, n, nb).transpose(2, 0, 1)
    )
    product_kernel.set_args(np.int32(n), np.int32(nb), gram_buf, y4_buf, state_buf, product_buf)
    step_kernel.set_args(
        product_buf,
        upload(rhs.T),
        upload(np.asarray(lam, dtype=np.float64) / lipschitz),
        state_buf,
        real(1.0 / lipschitz),
        np.int32(bool(nonneg)),
        upload(x_major),  # Y_0 = X_0
        x_buf,
        dual_buf,
        upload(np.ones(nb)),
        y4_buf,
        stats_buf,
        scratch(n * nb),
        scratch(n * nb),
        scratch(2 * n * nb),
    )
    test_kernel.set_args(np.int32(nb), real(float(tol) ** 2), stats_buf, state_buf)
    product_size = (-(-words // PRODUCT_LOCAL_SIZE) * PRODUCT_LOCAL_SIZE, blocks)
    queued = 0
    while queued < max_iter:
        for _ in range(min(ITERATIONS_PER_READ, max_iter - queued)):
            cl.enqueue_nd_range_kernel(queue, product_kernel, product_size, (PRODUCT_LOCAL_SIZE, 1))
            cl.enqueue_nd_range_kernel(queue, step_kernel, (nb * local,), (local,))
            cl.enqueue_nd_range_kernel(queue, test_kernel, (1,), None)
            queued += 1
        cl.enqueue_copy(queue, state_host, state_buf, is_blocking=True)
        if state_host[0]:
            break
    images = np.empty((nb, n), dtype=real)
    dual_out = np.empty((nb, 2, n), dtype=real)
    cl.enqueue_copy(queue, images, x_buf)
    cl.enqueue_copy(queue, dual_out, dual_buf, is_blocking=True)
    return (
        np.ascontiguousarray(images.T, dtype=np.float64),
        np.ascontiguousarray(dual_out.transpose(1, 2, 0), dtype=np.float64).reshape(2, *shape, nb),
        int(state_host[1]),
        bool(state_host[0]),
    )
