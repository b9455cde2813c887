/* tv_gram_product.cl - P = G Y for the FISTA iterations of the TV fit.
 *
 * One work-item computes eight pixels of four problems:
 *   gid0 = i  pixels 8i .. 8i + 7 (row-major over the scene image); items
 *             past the last pixel return
 *   gid1 = c  problems b = 4c .. 4c + 3
 *
 *   P[b][p] = sum_j G[j][p] Y[b][j]
 *
 * G is symmetric, so the sum runs down columns 8i .. 8i + 7: a work-item
 * loads eight neighbouring words of each row of G as one float8 and the
 * four problems' Y[.][j] as one float4, and keeps 4 float8 sums.  Explicit
 * vectors because PoCL's CPU device did not vectorize the one-pixel form
 * across work-items: 0.92 ms against 0.16 ms for N = 1,044, B = 3 (one
 * thread of OpenBLAS: 0.4-0.57 ms, two: 0.27 ms).  Single precision, as
 * the host's G.X in engine/tv.py; the sums are stored as real_t for the
 * step kernel.
 *
 * Inputs (__global, read-only):
 *   gram  [N][N8]   float   G, row-major, rows padded with zeros to N8
 *                           (N rounded up to a multiple of 8) columns
 *   y4    [C][N]    float4  Y[4c + k][j] in lane k (lanes past B are 0)
 *   done  [1]       int     nonzero: the iterations have stopped, do nothing
 * Output:
 *   product [B][N]  real_t  P, problem-major
 * Scalars: n = N, nb = B.
 * Compile-time: REAL_DOUBLE (0/1).
 */

#if REAL_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double real_t;
#else
typedef float real_t;
#endif

__kernel void tv_gram_product(const int n, const int nb, __global const float8 *gram,
                              __global const float4 *y4, __global const int *done,
                              __global real_t *product)
{
    const int i = get_global_id(0);
    const int c = get_global_id(1);
    const int stride = (n + 7) / 8; /* float8 words per row of G */
    if (i >= stride || done[0]) return;
    __global const float4 *y = y4 + (size_t)c * n;
    float8 s0 = 0, s1 = 0, s2 = 0, s3 = 0;
    for (int j = 0; j < n; ++j) {
        const float8 g = gram[(size_t)j * stride + i];
        const float4 v = y[j];
        s0 += g * v.s0;
        s1 += g * v.s1;
        s2 += g * v.s2;
        s3 += g * v.s3;
    }
    const int b = 4 * c;
    for (int k = 0; k < 8; ++k) {
        const int p = 8 * i + k;
        if (p >= n) break;
        product[(size_t)b * n + p] = s0[k];
        if (b + 1 < nb) product[(size_t)(b + 1) * n + p] = s1[k];
        if (b + 2 < nb) product[(size_t)(b + 2) * n + p] = s2[k];
        if (b + 3 < nb) product[(size_t)(b + 3) * n + p] = s3[k];
    }
}
