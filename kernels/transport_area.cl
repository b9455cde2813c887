/* transport_area.cl - light-transport matrices A(p_o) for occluders made of
 * fronto-parallel, axis-aligned rectangles (the flat plate and its stand),
 * with the visibility integrated exactly over each sample cell.
 *
 * One work-item computes one patch row of A[c][m][:]:
 *   gid0 = r  scene patch row (row 0 = top); its patches n = r * scene_cols + j
 *             are row-major over the scene image (column 0 = largest x)
 *   gid1 = m  wall pixel, row-major over the measurement image (row 0 = top,
 *             column 0 = smallest x)
 *   gid2 = c  candidate occluder position of the batch
 *
 *   A[c][m][n] = D^2 * (W*H / L) * sum_s  mu_h * mu_v / r^4 * v_c(s, m)
 *
 * The patch is split into L = S*S cells (the sample grid of transport.cl:
 * cell (iz, ix) is centred on the patch centre plus (offset_x[ix],
 * offset_z[iz]) and measures W/S x H/S).  The radiometric weight is taken at
 * the cell centre (midpoint rule), but v_c(s, m) is the exact fraction of the
 * cell that wall pixel m sees: a rectangle [x0, x1] x [z0, z1] at depth y
 * projects from wall point W onto the scene plane as the rectangle
 *   [s x0 + (1 - s) W_x, s x1 + (1 - s) W_x] x [same in z],  s = D / (D - y),
 * and its overlap with an axis-aligned cell is the product of two interval
 * overlaps.  The host guarantees the rectangles' projections never overlap
 * each other (coplanar rectangles with disjoint interiors), so the shadowed
 * fraction is the sum over rectangles:
 *   v_c(s, m) = 1 - sum_r ovx_r(ix) * ovz_r(iz)   (fractions of the cell).
 * A(p_o) is therefore continuous (piecewise smooth) in p_o, where point
 * sampling makes it piecewise constant; as S grows both converge to the same
 * integral.
 *
 * Work per patch row.  The work-item copies the row of the unshadowed sums
 * W (transport_unoccluded.cl), then, rectangle by rectangle, tests the row
 * once in z (most rows of most wall pixels are not reached) and the row's
 * patches in x, and subtracts the shadowed part from the patches it reaches.
 * A patch that lies wholly inside one rectangle's projection is wholly dark:
 * its entry is 0, without evaluating the cells (that W minus the sum of all
 * its cells' weights would leave float rounding, clamped to 0 or a few ulp of
 * W above it).  Only the patches on the projection's rim evaluate the S*S
 * cell weights.  Per-row work instead of per-entry work replaces M*N index
 * divisions and rectangle tests by M*rows of them, and each work-item writes
 * scene_cols consecutive entries.
 *
 * Inputs (__global, read-only):
 *   wall_x  [wall_cols]              geom_t  wall-pixel centre x, metres
 *   wall_z  [wall_rows]              geom_t  wall-pixel centre z
 *   patch_x [scene_cols]             geom_t  patch centre x
 *   patch_z [scene_rows]             geom_t  patch centre z
 *   offset_x[S], offset_z[S]         geom_t  cell-centre offsets from the patch centre
 *   mu_h    [wall_cols][scene_cols*S] float  horizontal fall-off per cell column
 *   mu_v    [wall_rows][scene_rows*S] float  vertical fall-off per cell row
 *   rects   [C][n_rects][5]          geom_t  (s x0, s x1, s z0, s z1, 1 - s)
 *   unoccluded [M][N]                float   the sum without visibility
 *                                            (transport_unoccluded.cl), which
 *                                            the shadowed fractions are
 *                                            subtracted from
 * Scalars: distance D, half cell extents (half_cw, half_ch),
 *          scale = D^2 W H / L.
 * Output:
 *   out     [C][M][N]                float   row-major, M = wall_rows*wall_cols
 *                                            (a work-item writes scene_cols
 *                                            consecutive entries)
 * Compile-time: S (cells per axis), GEOM_DOUBLE (0/1).
 */

#if GEOM_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double geom_t;
#else
typedef float geom_t;
#endif

/* Length of [a0, a1] ∩ [b0, b1] (0 when they are disjoint). */
inline geom_t overlap(geom_t a0, geom_t a1, geom_t b0, geom_t b1)
{
    return fmax((geom_t)0, fmin(a1, b1) - fmax(a0, b0));
}

__kernel void transport_area(const int wall_cols, const int scene_cols, const int n_rects,
                             const geom_t distance, const geom_t half_cw, const geom_t half_ch,
                             const float scale,
                             __global const geom_t *wall_x, __global const geom_t *wall_z,
                             __global const geom_t *patch_x, __global const geom_t *patch_z,
                             __global const geom_t *offset_x, __global const geom_t *offset_z,
                             __global const float *mu_h, __global const float *mu_v,
                             __global const geom_t *rects, __global const float *unoccluded,
                             __global float *out)
{
    const int jr = get_global_id(0);
    const int m = get_global_id(1);
    const int c = get_global_id(2);
    const int scene_rows = get_global_size(0);
    const int n_scene = scene_rows * scene_cols;
    const int n_wall = get_global_size(1);

    const int wr = m / wall_cols, wc = m % wall_cols;
    const geom_t wx = wall_x[wc], wz = wall_z[wr];
    const geom_t cz = patch_z[jr];
    const size_t first = (size_t)m * n_scene + (size_t)jr * scene_cols;
    __global float *row_out = out + (size_t)c * n_wall * n_scene + first;

    /* The unshadowed sums, then the shadowed part subtracted rectangle by
     * rectangle (unscaled, as W is). */
    for (int j = 0; j < scene_cols; ++j)
        row_out[j] = unoccluded[first + j];

    const float d2 = (float)(distance * distance);
    const float dzc = (float)(cz - wz);
    __global const float *mv = mu_v + (size_t)wr * scene_rows * S + jr * S;
    const geom_t half_w = half_cw * S, half_h = half_ch * S;
    const geom_t inv_w = 1 / (2 * half_cw), inv_h = 1 / (2 * half_ch);
    __global const geom_t *rect = rects + (size_t)c * n_rects * 5;
    for (int r = 0; r < n_rects; ++r) {
        __global const geom_t *q = rect + 5 * r;
        const geom_t z0 = q[2] + q[4] * wz - cz, z1 = q[3] + q[4] * wz - cz;
        if (z1 <= -half_h || z0 >= half_h)
            continue; /* the row is out of this rectangle's reach */
        float ovz[S];
        int full_z = 1;
        for (int i = 0; i < S; ++i) {
            ovz[i] = (float)(overlap(z0, z1, offset_z[i] - half_ch, offset_z[i] + half_ch) * inv_h);
            full_z &= ovz[i] == 1.0f;
        }
        const geom_t sx0 = q[0] + q[4] * wx, sx1 = q[1] + q[4] * wx;
        for (int jc = 0; jc < scene_cols; ++jc) {
            const geom_t cx = patch_x[jc];
            const geom_t x0 = sx0 - cx, x1 = sx1 - cx;
            if (x1 <= -half_w || x0 >= half_w)
                continue;
            float ovx[S];
            int full = full_z;
            for (int i = 0; i < S; ++i) {
                ovx[i] = (float)(overlap(x0, x1, offset_x[i] - half_cw, offset_x[i] + half_cw) * inv_w);
                full &= ovx[i] == 1.0f;
            }
            if (full) {
                row_out[jc] = 0.0f; /* wholly inside the projection */
                continue;
            }
            /* on the rim: the cells' weights mu_h / r^4, mu_v per cell row */
            const float dxc = (float)(cx - wx);
            __global const float *mh = mu_h + (size_t)wc * scene_cols * S + jc * S;
            float shadow = 0.0f;
            for (int iz = 0; iz < S; ++iz) {
                if (ovz[iz] == 0.0f)
                    continue;
                const float dz = dzc + (float)offset_z[iz];
                const float base = d2 + dz * dz;
                float row = 0.0f;
                for (int ix = 0; ix < S; ++ix) {
                    const float dx = dxc + (float)offset_x[ix];
                    const float r2 = base + dx * dx;
                    row += mh[ix] / (r2 * r2) * ovx[ix];
                }
                shadow += mv[iz] * ovz[iz] * row;
            }
            row_out[jc] -= shadow;
        }
    }
    for (int j = 0; j < scene_cols; ++j)
        row_out[j] = fmax(row_out[j], 0.0f) * scale;
}
