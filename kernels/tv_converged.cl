/* tv_converged.cl - the stopping test after each FISTA iteration of the TV fit.
 *
 * One work-item (global size 1).  Unless the iterations have already
 * stopped, counts this one and stops them when every problem's step is
 * small:  |s_b| <= tol |X_b|  for all b  (engine/tv.py's test, on squares:
 * |s_b|^2 <= tol^2 max(|X_b|^2, 1e-60)).  Once done is set, the product and
 * step kernels of the iterations already queued return at once, so the host
 * can queue several iterations between two reads.
 *
 * Inputs (__global, read-only):
 *   stats [B][2]  real_t  |s_b|^2 and |X_b|^2 from tv_fista_step
 * In/out (__global):
 *   state [2]     int     state[0] done (0/1), state[1] iterations counted
 * Scalars: nb = B, tol2 = tol^2.
 * Compile-time: REAL_DOUBLE (0/1).
 */

#if REAL_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double real_t;
#else
typedef float real_t;
#endif

__kernel void tv_converged(const int nb, const real_t tol2, __global const real_t *stats,
                           __global int *state)
{
    if (state[0]) return;
    state[1] += 1;
    for (int b = 0; b < nb; ++b)
        if (stats[2 * b] > tol2 * fmax(stats[2 * b + 1], (real_t)1e-60)) return;
    state[0] = 1;
}
