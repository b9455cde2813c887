/* transport_unoccluded.cl - the light-transport matrix with nothing in the way.
 *
 * One work-item computes one entry W[m][n]:
 *   gid0 = n  scene patch, row-major over the scene image (row 0 = top,
 *             column 0 = largest x)
 *   gid1 = m  wall pixel, row-major over the measurement image (row 0 = top,
 *             column 0 = smallest x)
 *
 *   W[m][n] = sum_{iz} mu_v[iz] * sum_{ix} mu_h[ix] / r^4,
 *   r^2 = D^2 + (patch_x + offset_x[ix] - wall_x)^2 + (patch_z + offset_z[iz] - wall_z)^2
 *
 * the midpoint-rule sum of transport.cl and transport_area.cl over the
 * patch's L = S*S samples (cells) without any visibility factor and without
 * their common scale D^2 W H / L.  It does not depend on the occluder, so the
 * host computes it once per setup; the visibility kernels copy W[m][n] for
 * every (m, n) whose patch no occluder primitive can touch (most of them:
 * the shadow covers a small part of the wall) and evaluate the samples only
 * for the rest.
 *
 * Vector form.  Where S is a multiple of 4 a work-item sums each sample row
 * four samples at a time in float4 lanes (the squared x offsets and the
 * fall-off mu_h loaded once per item), and adds the lanes at the end: 2.8x
 * faster than the scalar loop at full size on PoCL's CPU device (0.82 ->
 * 0.30 s for the 15,876 x 1,044 x 64 sums; float8 lanes took 0.42 s), the
 * entries within 2.1e-7 of the largest of the scalar sum's (summation order).
 * The ray kernel's own sum over a patch no sample of which is shadowed
 * (transport.cl, a patch its triangles' boxes reach) runs in scalar order,
 * so there the two agree to that rounding rather than bit for bit.
 *
 * Inputs (__global, read-only):
 *   wall_x  [wall_cols]              geom_t  wall-pixel centre x, metres
 *   wall_z  [wall_rows]              geom_t  wall-pixel centre z
 *   patch_x [scene_cols]             geom_t  patch centre x
 *   patch_z [scene_rows]             geom_t  patch centre z
 *   offset_x[S], offset_z[S]         geom_t  sample offsets from the centre
 *   mu_h    [wall_cols][scene_cols*S] float  horizontal fall-off per sample column
 *   mu_v    [wall_rows][scene_rows*S] float  vertical fall-off per sample row
 * Scalar: distance D.
 * Output:
 *   out     [M][N]                   float   row-major, M = wall_rows*wall_cols
 * Compile-time: S (samples per axis), GEOM_DOUBLE (0/1).
 */

#if GEOM_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double geom_t;
#else
typedef float geom_t;
#endif

__kernel void transport_unoccluded(const int wall_cols, const int scene_cols,
                                   const geom_t distance,
                                   __global const geom_t *wall_x, __global const geom_t *wall_z,
                                   __global const geom_t *patch_x, __global const geom_t *patch_z,
                                   __global const geom_t *offset_x, __global const geom_t *offset_z,
                                   __global const float *mu_h, __global const float *mu_v,
                                   __global float *out)
{
    const int n = get_global_id(0);
    const int m = get_global_id(1);
    const int n_scene = get_global_size(0);

    const int wr = m / wall_cols, wc = m % wall_cols;
    const int jr = n / scene_cols, jc = n % scene_cols;
    const geom_t wx = wall_x[wc], wz = wall_z[wr];
    const geom_t cx = patch_x[jc], cz = patch_z[jr];

    const float d2 = (float)(distance * distance);
    const float dxc = (float)(cx - wx), dzc = (float)(cz - wz);
    __global const float *mh = mu_h + (size_t)wc * scene_cols * S + jc * S;
    __global const float *mv = mu_v + (size_t)wr * (n_scene / scene_cols) * S + jr * S;
#if S % 4 == 0
    float4 dx[S / 4], h[S / 4];
    for (int k = 0; k < S / 4; ++k) {
        dx[k] = dxc + (float4)((float)offset_x[4 * k], (float)offset_x[4 * k + 1],
                               (float)offset_x[4 * k + 2], (float)offset_x[4 * k + 3]);
        dx[k] *= dx[k];
        h[k] = vload4(k, mh);
    }
    float4 acc4 = (float4)(0.0f);
    for (int iz = 0; iz < S; ++iz) {
        const float dz = dzc + (float)offset_z[iz];
        const float base = d2 + dz * dz;
        float4 row = (float4)(0.0f);
        for (int k = 0; k < S / 4; ++k) {
            const float4 r2 = base + dx[k];
            row += h[k] / (r2 * r2);
        }
        acc4 += mv[iz] * row;
    }
    const float acc = (acc4.x + acc4.y) + (acc4.z + acc4.w);
#else
    float acc = 0.0f;
    for (int iz = 0; iz < S; ++iz) {
        const float dz = dzc + (float)offset_z[iz];
        const float base = d2 + dz * dz;
        float row = 0.0f;
        for (int ix = 0; ix < S; ++ix) {
            const float dx = dxc + (float)offset_x[ix];
            const float r2 = base + dx * dx;
            row += mh[ix] / (r2 * r2);
        }
        acc += mv[iz] * row;
    }
#endif
    out[(size_t)m * n_scene + n] = acc;
}
