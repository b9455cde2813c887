/* transport.cl - light-transport matrices A(p_o) by ray casting.
 *
 * One work-item computes one entry A[c][m][n]:
 *   gid0 = n  scene patch, row-major over the scene image (row 0 = top,
 *             column 0 = largest x)
 *   gid1 = m  wall pixel, row-major over the measurement image (row 0 = top,
 *             column 0 = smallest x)
 *   gid2 = c  candidate occluder position of the batch
 *
 *   A[c][m][n] = D^2 * (W*H / L) * sum_s  mu_h * mu_v / r^4 * V_c(s, m)
 *
 * the midpoint rule for the integral over patch n of
 * cos(theta_scene) cos(theta_wall) / r^2 * mu = D^2 / r^4 * mu (parallel
 * planes a distance D apart), with L = S*S samples on a regular grid inside
 * the patch (sample (iz, ix) at the patch centre plus (offset_x[ix],
 * offset_z[iz])).  V_c(s, m) is 1 when the segment from sample s (y = 0) to
 * wall pixel m (y = D) misses every occluder triangle of candidate c.
 *
 * Visibility.  The segment from P to W hits a triangle lying strictly between
 * the planes exactly when P lies inside the triangle's central projection
 * from W onto the scene plane.  A vertex (x, y, z) projects to
 *   x' = s x + (1 - s) W_x,  z' = s z + (1 - s) W_z,  s = D / (D - y),
 * so the host passes per vertex (s x, s z, 1 - s) and the kernel projects
 * each triangle once per (m, n), culls it against the patch's bounding box,
 * and tests the samples with three edge functions (inclusive bounds, so a
 * point on an edge shared by two triangles is shadowed).  Projection and
 * edge functions use geom_t (double where the device has cl_khr_fp64) in
 * coordinates relative to the patch centre, so that classification agrees
 * with a float64 ray-triangle test except within ~1e-12 m of an edge.
 *
 * Culling.  The host passes the axis-aligned bounding box of each group of
 * BOX_GROUP triangles and of the whole occluder.  A box
 * [x0, x1] x [y0, y1] x [z0, z1] projects from W into the rectangle spanned
 * by its four (x, y) corners (x' = W_x + s(y) (x - W_x) is monotone in x and
 * in y), so one test per box, with a margin of BOX_MARGIN metres, skips
 * every triangle that cannot reach the patch; it only decides which
 * triangles are tested, never the result.
 *
 * Fast path.  When no triangle's projection reaches the patch's bounding box
 * (most (m, n) pairs: the shadow covers a small part of the wall) every
 * sample is visible and the entry is the occluder-independent sum that the
 * host computed once per setup with transport_unoccluded.cl, in the same
 * arithmetic; it is copied instead of summed again.
 *
 * Inputs (__global, read-only):
 *   wall_x  [wall_cols]              geom_t  wall-pixel centre x, metres
 *   wall_z  [wall_rows]              geom_t  wall-pixel centre z
 *   patch_x [scene_cols]             geom_t  patch centre x
 *   patch_z [scene_rows]             geom_t  patch centre z
 *   offset_x[S], offset_z[S]         geom_t  sample offsets from the centre
 *   mu_h    [wall_cols][scene_cols*S] float  horizontal fall-off per sample column
 *   mu_v    [wall_rows][scene_rows*S] float  vertical fall-off per sample row
 *   proj    [C][n_tris][3][3]        geom_t  (s x, s z, 1 - s) per vertex
 *   bounds  [C][n_groups + 1][10]    geom_t  per group of BOX_GROUP triangles, then
 *                                            the whole occluder: (s0 x0, s0 x1,
 *                                            s0 z0, s0 z1, 1 - s0, s1 x0, s1 x1,
 *                                            s1 z0, s1 z1, 1 - s1), s0, s1 of y0, y1
 *   unoccluded [M][N]                float   the sum without visibility
 *                                            (transport_unoccluded.cl)
 * Scalars: distance D, half patch extents (half_w, half_h), scale = D^2 W H / L.
 * Output:
 *   out     [C][M][N]                float   row-major, M = wall_rows*wall_cols
 * Compile-time: S (samples per axis), GEOM_DOUBLE (0/1).
 */

#if GEOM_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double geom_t;
#else
typedef float geom_t;
#endif

#define L_SAMPLES (S * S)
#define MASK_WORDS ((L_SAMPLES + 31) / 32)
#define CHUNK 8     /* triangles whose edge functions are held at once */
#define BOX_GROUP 4 /* triangles per culling box; divides CHUNK */
#define BOX_MARGIN ((geom_t)1e-6)

/* 1 when the projection of box b from wall point (wx, wz) cannot reach the
 * patch [cx - hw, cx + hw] x [cz - hh, cz + hh] */
static int box_misses(__global const geom_t *b, const geom_t wx, const geom_t wz,
                      const geom_t cx, const geom_t cz, const geom_t hw, const geom_t hh)
{
    const geom_t xlo = fmin(b[0] + b[4] * wx, b[5] + b[9] * wx) - cx;
    const geom_t xhi = fmax(b[1] + b[4] * wx, b[6] + b[9] * wx) - cx;
    const geom_t zlo = fmin(b[2] + b[4] * wz, b[7] + b[9] * wz) - cz;
    const geom_t zhi = fmax(b[3] + b[4] * wz, b[8] + b[9] * wz) - cz;
    return xhi < -hw - BOX_MARGIN || xlo > hw + BOX_MARGIN || zhi < -hh - BOX_MARGIN ||
           zlo > hh + BOX_MARGIN;
}

__kernel void transport(const int wall_cols, const int scene_cols, const int n_tris,
                        const geom_t distance, const geom_t half_w, const geom_t half_h,
                        const float scale,
                        __global const geom_t *wall_x, __global const geom_t *wall_z,
                        __global const geom_t *patch_x, __global const geom_t *patch_z,
                        __global const geom_t *offset_x, __global const geom_t *offset_z,
                        __global const float *mu_h, __global const float *mu_v,
                        __global const geom_t *proj, __global const geom_t *bounds,
                        __global const float *unoccluded,
                        __global float *out)
{
    const int n = get_global_id(0);
    const int m = get_global_id(1);
    const int c = get_global_id(2);
    const int n_scene = get_global_size(0);
    const int n_wall = get_global_size(1);

    const int wr = m / wall_cols, wc = m % wall_cols;
    const int jr = n / scene_cols, jc = n % scene_cols;
    const geom_t wx = wall_x[wc], wz = wall_z[wr];
    const geom_t cx = patch_x[jc], cz = patch_z[jr];

    uint shadow[MASK_WORDS];
    for (int i = 0; i < MASK_WORDS; ++i)
        shadow[i] = 0u;

    __global const geom_t *tri = proj + (size_t)c * n_tris * 9;
    const int n_groups = (n_tris + BOX_GROUP - 1) / BOX_GROUP;
    __global const geom_t *box = bounds + (size_t)c * (n_groups + 1) * 10;
    int touched = 0;
    /* the whole occluder's box first: when it misses, no triangle is tested */
    const int n_tested =
        box_misses(box + n_groups * 10, wx, wz, cx, cz, half_w, half_h) ? 0 : n_tris;
    for (int t0 = 0; t0 < n_tested; t0 += CHUNK) {
        /* edge functions e(p) = e0 + ex * pz - ez * px, >= 0 inside */
        geom_t e0[CHUNK][3], ex[CHUNK][3], ez[CHUNK][3];
        int k = 0;
        const int t1 = min(t0 + CHUNK, n_tris);
        for (int t = t0; t < t1; ++t) {
            if (t % BOX_GROUP == 0 &&
                box_misses(box + (t / BOX_GROUP) * 10, wx, wz, cx, cz, half_w, half_h)) {
                t += BOX_GROUP - 1; /* the loop's ++t moves to the next group */
                continue;
            }
            __global const geom_t *p = tri + t * 9;
            geom_t qx[3], qz[3];
            for (int v = 0; v < 3; ++v) {
                qx[v] = p[3 * v] + p[3 * v + 2] * wx - cx;
                qz[v] = p[3 * v + 1] + p[3 * v + 2] * wz - cz;
            }
            if (fmax(fmax(qx[0], qx[1]), qx[2]) < -half_w ||
                fmin(fmin(qx[0], qx[1]), qx[2]) > half_w ||
                fmax(fmax(qz[0], qz[1]), qz[2]) < -half_h ||
                fmin(fmin(qz[0], qz[1]), qz[2]) > half_h)
                continue;
            const geom_t area2 = (qx[1] - qx[0]) * (qz[2] - qz[0]) -
                                 (qz[1] - qz[0]) * (qx[2] - qx[0]);
            if (area2 == 0)
                continue;
            const geom_t sgn = area2 > 0 ? 1 : -1;
            for (int a = 0; a < 3; ++a) {
                const int b = (a + 1) % 3;
                const geom_t dx = qx[b] - qx[a], dz = qz[b] - qz[a];
                ex[k][a] = sgn * dx;
                ez[k][a] = sgn * dz;
                e0[k][a] = sgn * (dz * qx[a] - dx * qz[a]);
            }
            ++k;
        }
        if (k == 0)
            continue;
        touched = 1;
        for (int iz = 0; iz < S; ++iz) {
            const geom_t pz = offset_z[iz];
            for (int ix = 0; ix < S; ++ix) {
                const int s = iz * S + ix;
                if (shadow[s >> 5] & (1u << (s & 31)))
                    continue;
                const geom_t px = offset_x[ix];
                for (int i = 0; i < k; ++i) {
                    if (e0[i][0] + ex[i][0] * pz - ez[i][0] * px >= 0 &&
                        e0[i][1] + ex[i][1] * pz - ez[i][1] * px >= 0 &&
                        e0[i][2] + ex[i][2] * pz - ez[i][2] * px >= 0) {
                        shadow[s >> 5] |= 1u << (s & 31);
                        break;
                    }
                }
            }
        }
    }

    const size_t at = ((size_t)c * n_wall + m) * n_scene + n;
    if (!touched) {
        out[at] = unoccluded[(size_t)m * n_scene + n] * scale;
        return;
    }

    const float d2 = (float)(distance * distance);
    const float dxc = (float)(cx - wx), dzc = (float)(cz - wz);
    __global const float *mh = mu_h + (size_t)wc * scene_cols * S + jc * S;
    __global const float *mv = mu_v + (size_t)wr * (n_scene / scene_cols) * S + jr * S;
    float acc = 0.0f;
    for (int iz = 0; iz < S; ++iz) {
        const float dz = dzc + (float)offset_z[iz];
        const float base = d2 + dz * dz;
        float row = 0.0f;
        for (int ix = 0; ix < S; ++ix) {
            const int s = iz * S + ix;
            if (shadow[s >> 5] & (1u << (s & 31)))
                continue;
            const float dx = dxc + (float)offset_x[ix];
            const float r2 = base + dx * dx;
            row += mh[ix] / (r2 * r2);
        }
        acc += mv[iz] * row;
    }
    out[at] = acc * scale;
}
