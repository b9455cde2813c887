/* tv_fista_step.cl - one FISTA iteration of the TV-regularized fit, after G.Y.
 *
 * tv_gram_product.cl forms P = G Y_k; this kernel does the rest of
 * iteration k for B problems at once (engine/tv.py states the problem and
 * the scheme), one work-group per problem b:
 *
 *   z     = Y_k - 2 (P - H) / L                    gradient step
 *   X_new = argmin_{f >= 0} 1/2 |f - z|^2 + tau_b TV(f)
 *           by NINNER iterations of FGP on the dual, warm-started from
 *           dual (Beck & Teboulle 2009; the dual's own momentum restarts at
 *           t = 1 in every call), then f = max(z + tau_b div p, 0)
 *   s     = X_new - X_k
 *   restart when (Y_k - X_new) . s > 0 (O'Donoghue & Candes 2015): t_b = 1
 *   t'    = (1 + sqrt(1 + 4 t_b^2)) / 2
 *   Y_k+1 = X_new + ((t_b - 1) / t') s,   X_k+1 = X_new,   t_b = t'
 *
 * with the forward-difference gradient (Neumann boundary) and its negative
 * adjoint, the divergence, of engine/operators.py, and the FGP step
 * 1 / (8 tau_b) (0 where tau_b = 0).  The arithmetic is that of the NumPy
 * reference (tv.prox_tv_nonneg and the loop of tv.solve_tv_normal) in
 * real_t.  tv_converged.cl then applies the stopping test to stats.
 *
 * Memory layout: problem-major, so that work-groups on different cores never
 * write to one cache line (interleaved [N][B] arrays made the kernel 3.5x
 * slower on PoCL's CPU device): image arrays [B][N] (pixel n = row * COLS +
 * col, row 0 at the top), the dual and its momentum copy [B][2][N]
 * (component 0 vertical, 1 horizontal).
 *
 * Inputs (__global, read-only):
 *   product [B][N]  real_t  P = G Y_k
 *   rhs     [B][N]  real_t  H = B^T d per problem
 *   tau     [B]     real_t  lambda_b / L
 *   done    [1]     int     nonzero: the iterations have stopped, do nothing
 * In/out (__global):
 *   y       [B][N]  real_t  Y_k in, Y_k+1 out
 *   x       [B][N]  real_t  X_k in, X_k+1 out
 *   dual    [B][2][N] real_t  FGP dual p: warm start in, last iterate out
 *   t       [B]     real_t  FISTA momentum t_b
 * Output:
 *   y4      [C][N]  float4  Y_k+1[4c + k] in lane k, for tv_gram_product
 *   stats   [B][2]  real_t  |s|^2 and |X_k+1|^2, for tv_converged
 * Scratch (__global): z [B][N], f [B][N], q [B][2][N]  real_t
 * Local: partial [GROUP] real_t  work-group sums
 * Scalars: inv_lipschitz = 1/L, nonneg (0/1).
 * Compile-time: ROWS, COLS (image shape), NINNER (FGP iterations), GROUP
 * (work-items per group), REAL_DOUBLE (0/1).
 * Launch: global size B * GROUP, local size GROUP (a work-item takes
 * pixels local_id, local_id + GROUP, ...; on a CPU one item per group
 * is fastest, there being no work-item loop to run around the barriers).
 */

#if REAL_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double real_t;
#else
typedef float real_t;
#endif

#define NPIX (ROWS * COLS)
#define AT(n) (b * NPIX + (n))                /* image array [B][N] */
#define DUAL(k, n) ((2 * b + (k)) * NPIX + (n)) /* dual array [B][2][N] */

/* div q at pixel n: the negative adjoint of the forward differences. */
static real_t divergence_at(__global const real_t *q, const int n, const int b)
{
    const int row = n / COLS, col = n % COLS;
    real_t d = 0;
    if (row < ROWS - 1) d += q[DUAL(0, n)];
    if (row > 0) d -= q[DUAL(0, n - COLS)];
    if (col < COLS - 1) d += q[DUAL(1, n)];
    if (col > 0) d -= q[DUAL(1, n - 1)];
    return d;
}

/* Sum over the work-group of each work-item's value; every item gets it. */
static real_t group_sum(__local real_t *partial, real_t value)
{
    const int lid = get_local_id(0);
    const int size = get_local_size(0);
    partial[lid] = value;
    barrier(CLK_LOCAL_MEM_FENCE);
    real_t total = 0;
    for (int i = 0; i < size; ++i) total += partial[i];
    barrier(CLK_LOCAL_MEM_FENCE);
    return total;
}

__kernel void tv_fista_step(__global const real_t *product, __global const real_t *rhs,
                            __global const real_t *tau, __global const int *done,
                            const real_t inv_lipschitz, const int nonneg, __global real_t *y,
                            __global real_t *x, __global real_t *dual, __global real_t *t,
                            __global float *y4, __global real_t *stats, __global real_t *z,
                            __global real_t *f, __global real_t *q)
{
    __local real_t partial[GROUP];
    if (done[0]) return;
    const int b = get_group_id(0);
    const int lid = get_local_id(0);
    const int size = get_local_size(0);
    const real_t tau_b = tau[b];
    const real_t step = tau_b > 0 ? (real_t)1 / (8 * tau_b) : (real_t)0;
    const real_t t_in = t[b]; /* read before item 0 overwrites it at the end */

    for (int n = lid; n < NPIX; n += size) {
        z[AT(n)] = y[AT(n)] - 2 * (product[AT(n)] - rhs[AT(n)]) * inv_lipschitz;
        q[DUAL(0, n)] = dual[DUAL(0, n)];
        q[DUAL(1, n)] = dual[DUAL(1, n)];
    }
    barrier(CLK_GLOBAL_MEM_FENCE);

    /* FGP on the dual; p lives in dual[], its extrapolation in q[] */
    real_t tk = 1;
    for (int k = 0; k < NINNER; ++k) {
        for (int n = lid; n < NPIX; n += size) {
            real_t v = z[AT(n)] + tau_b * divergence_at(q, n, b);
            f[AT(n)] = nonneg ? fmax(v, (real_t)0) : v;
        }
        barrier(CLK_GLOBAL_MEM_FENCE);
        const real_t t_next = (real_t)0.5 * (1 + sqrt(1 + 4 * tk * tk));
        const real_t momentum = (tk - 1) / t_next;
        for (int n = lid; n < NPIX; n += size) {
            const int row = n / COLS, col = n % COLS;
            const real_t fn = f[AT(n)];
            const real_t gv = row < ROWS - 1 ? f[AT(n + COLS)] - fn : (real_t)0;
            const real_t gh = col < COLS - 1 ? f[AT(n + 1)] - fn : (real_t)0;
            real_t pv = q[DUAL(0, n)] + step * gv;
            real_t ph = q[DUAL(1, n)] + step * gh;
            const real_t norm = fmax((real_t)1, sqrt(pv * pv + ph * ph));
            pv /= norm;
            ph /= norm;
            q[DUAL(0, n)] = pv + momentum * (pv - dual[DUAL(0, n)]);
            q[DUAL(1, n)] = ph + momentum * (ph - dual[DUAL(1, n)]);
            dual[DUAL(0, n)] = pv;
            dual[DUAL(1, n)] = ph;
        }
        barrier(CLK_GLOBAL_MEM_FENCE);
        tk = t_next;
    }

    /* the proximal point, the step and the restart test */
    real_t against = 0, step2 = 0, norm2 = 0;
    for (int n = lid; n < NPIX; n += size) {
        real_t v = z[AT(n)] + tau_b * divergence_at(dual, n, b);
        v = nonneg ? fmax(v, (real_t)0) : v;
        const real_t s = v - x[AT(n)];
        against += (y[AT(n)] - v) * s;
        step2 += s * s;
        norm2 += v * v;
        x[AT(n)] = v;
        f[AT(n)] = s;
    }
    against = group_sum(partial, against);
    step2 = group_sum(partial, step2);
    norm2 = group_sum(partial, norm2);
    const real_t tb = against > 0 ? (real_t)1 : t_in;
    const real_t t_next = (real_t)0.5 * (1 + sqrt(1 + 4 * tb * tb));
    const real_t momentum = (tb - 1) / t_next;
    __global float *lanes = y4 + (size_t)(b / 4) * NPIX * 4 + b % 4;
    for (int n = lid; n < NPIX; n += size) {
        const real_t v = x[AT(n)] + momentum * f[AT(n)];
        y[AT(n)] = v;
        lanes[4 * n] = (float)v;
    }
    if (lid == 0) {
        t[b] = t_next;
        stats[2 * b] = step2;
        stats[2 * b + 1] = norm2;
    }
}
