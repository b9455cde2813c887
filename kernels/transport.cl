/* transport.cl - light-transport matrices A(p_o) by ray casting.
 *
 * One work-item computes one patch row of A[c][m][:]:
 *   gid0 = r  scene patch row (row 0 = top); its patches n = r * scene_cols + j
 *             are row-major over the scene image (column 0 = largest x)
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
 * each triangle once per (m, c) and patch row (see Binning), culls it
 * against the patch's bounding box,
 * and tests the samples with three edge functions (inclusive bounds, so a
 * point on an edge shared by two triangles is shadowed).  Projection and
 * edge functions use geom_t (double where the device has cl_khr_fp64) in
 * coordinates relative to the patch centre, so that classification agrees
 * with a float64 ray-triangle test except within ~1e-12 m of an edge.
 *
 * Binning.  The work-item projects the occluder's triangles from W once,
 * TILE at a time, and keeps those whose projection's bounding box reaches its
 * patch row (with a margin of BIN_MARGIN metres); each patch of the row then
 * tests only the kept triangles against its own bounding box and evaluates
 * edge functions only for those that reach it.  Binning decides which
 * triangles are tested, never the result.  (With more than TILE triangles
 * the tiles are projected again for every patch.)
 *
 * Fast path.  When no triangle's projection reaches the patch's bounding box
 * (most (m, n) pairs: the shadow covers a small part of the wall) every
 * sample is visible and the entry is the occluder-independent sum that the
 * host computed once per setup with transport_unoccluded.cl (to float
 * rounding the sum this kernel would form); it is copied instead of summed
 * again.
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
 *   unoccluded [M][N]                float   the sum without visibility
 *                                            (transport_unoccluded.cl)
 * Scalars: distance D, half patch extents (half_w, half_h), scale = D^2 W H / L.
 * Output:
 *   out     [C][M][N]                float   row-major, M = wall_rows*wall_cols
 *                                            (a work-item writes scene_cols
 *                                            consecutive entries)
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
#define TILE 32  /* triangles projected and binned at once */
#define BIN_MARGIN ((geom_t)1e-6)

/* Mark the samples (iz0..iz1) x (ix0..ix1) of the patch (relative coordinates)
 * that lie inside the triangle with edge functions
 * e_a(p) = e0[a] + ex[a] * pz - ez[a] * px >= 0, a = 0, 1, 2. */
static void shade_triangle(uint *shadow, const geom_t *e0, const geom_t *ex, const geom_t *ez,
                           const int ix0, const int ix1, const int iz0, const int iz1,
                           __global const geom_t *offset_x, __global const geom_t *offset_z)
{
    for (int iz = iz0; iz <= iz1; ++iz) {
        const geom_t pz = offset_z[iz];
        const geom_t c0 = e0[0] + ex[0] * pz, c1 = e0[1] + ex[1] * pz, c2 = e0[2] + ex[2] * pz;
        for (int ix = ix0; ix <= ix1; ++ix) {
            const int s = iz * S + ix;
            if (shadow[s >> 5] & (1u << (s & 31)))
                continue;
            const geom_t px = offset_x[ix];
            if (c0 - ez[0] * px >= 0 && c1 - ez[1] * px >= 0 && c2 - ez[2] * px >= 0)
                shadow[s >> 5] |= 1u << (s & 31);
        }
    }
}

/* 1 when sample (iz, ix) lies inside the triangle (the test of shade_triangle) */
static int inside(const geom_t *e0, const geom_t *ex, const geom_t *ez, const geom_t px,
                  const geom_t pz)
{
    return e0[0] + ex[0] * pz - ez[0] * px >= 0 && e0[1] + ex[1] * pz - ez[1] * px >= 0 &&
           e0[2] + ex[2] * pz - ez[2] * px >= 0;
}

/* Project triangles base .. base + count - 1 from (wx, wz) and keep those whose
 * projection reaches [gx0, gx1] x [gz0, gz1]: their indices and the x extents
 * of their projections, in scene-plane coordinates.  Returns how many. */
static int bin_tile(__global const geom_t *tri, const int base, const int count,
                    const geom_t wx, const geom_t wz, const geom_t gx0, const geom_t gx1,
                    const geom_t gz0, const geom_t gz1, int idx[TILE], geom_t qlo[TILE],
                    geom_t qhi[TILE])
{
    int kept = 0;
    for (int i = 0; i < count; ++i) {
        __global const geom_t *p = tri + (base + i) * 9;
        geom_t xlo = INFINITY, xhi = -INFINITY, zlo = INFINITY, zhi = -INFINITY;
        for (int v = 0; v < 3; ++v) {
            const geom_t qx = p[3 * v] + p[3 * v + 2] * wx;
            const geom_t qz = p[3 * v + 1] + p[3 * v + 2] * wz;
            xlo = fmin(xlo, qx);
            xhi = fmax(xhi, qx);
            zlo = fmin(zlo, qz);
            zhi = fmax(zhi, qz);
        }
        if (xhi < gx0 || xlo > gx1 || zhi < gz0 || zlo > gz1)
            continue;
        idx[kept] = base + i;
        qlo[kept] = xlo;
        qhi[kept] = xhi;
        ++kept;
    }
    return kept;
}

__kernel void transport(const int wall_cols, const int scene_cols, const int n_tris,
                        const geom_t distance, const geom_t half_w, const geom_t half_h,
                        const float scale,
                        __global const geom_t *wall_x, __global const geom_t *wall_z,
                        __global const geom_t *patch_x, __global const geom_t *patch_z,
                        __global const geom_t *offset_x, __global const geom_t *offset_z,
                        __global const float *mu_h, __global const float *mu_v,
                        __global const geom_t *proj,
                        __global const float *unoccluded,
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

    /* the row's bounding box */
    const geom_t gx0 = fmin(patch_x[0], patch_x[scene_cols - 1]) - half_w - BIN_MARGIN;
    const geom_t gx1 = fmax(patch_x[0], patch_x[scene_cols - 1]) + half_w + BIN_MARGIN;
    const geom_t gz0 = cz - half_h - BIN_MARGIN, gz1 = cz + half_h + BIN_MARGIN;

    __global const geom_t *tri = proj + (size_t)c * n_tris * 9;
    int idx[TILE];
    geom_t qlo[TILE], qhi[TILE];
    const int one_tile = n_tris <= TILE;
    const int kept_once =
        one_tile ? bin_tile(tri, 0, n_tris, wx, wz, gx0, gx1, gz0, gz1, idx, qlo, qhi) : 0;
    /* one tile that reaches no patch of the row: no triangle is tested */
    const int n_tested = one_tile && kept_once == 0 ? 0 : n_tris;

#if S >= 6
    /* sample index of a relative coordinate u: u * S / (2 half) + (S - 1) / 2 */
    const geom_t inv_w = S / (2 * half_w), inv_h = S / (2 * half_h);
    const geom_t centre = (geom_t)0.5 * (S - 1);
    /* the patch's corner samples */
    const geom_t x0 = offset_x[0], x1 = offset_x[S - 1];
    const geom_t z0 = offset_z[0], z1 = offset_z[S - 1];
#endif

    const float d2 = (float)(distance * distance);
    const float dzc = (float)(cz - wz);
    __global const float *mv = mu_v + (size_t)wr * scene_rows * S + jr * S;
    __global const float *w0 = unoccluded + (size_t)m * n_scene + (size_t)jr * scene_cols;
    __global float *row_out = out + ((size_t)c * n_wall + m) * n_scene + (size_t)jr * scene_cols;

    for (int jc = 0; jc < scene_cols; ++jc) {
        const geom_t cx = patch_x[jc];
        uint shadow[MASK_WORDS];
        for (int i = 0; i < MASK_WORDS; ++i)
            shadow[i] = 0u;
        int touched = 0, full = 0;
        for (int base = 0; base < n_tested && !full; base += TILE) {
            const int kept =
                one_tile ? kept_once
                         : bin_tile(tri, base, min(TILE, n_tris - base), wx, wz, gx0, gx1, gz0,
                                    gz1, idx, qlo, qhi);
            for (int i = 0; i < kept; ++i) {
                if (qhi[i] - cx < -half_w || qlo[i] - cx > half_w)
                    continue;
                __global const geom_t *p = tri + idx[i] * 9;
                geom_t qx[3], qz[3];
                for (int v = 0; v < 3; ++v) {
                    qx[v] = p[3 * v] + p[3 * v + 2] * wx - cx;
                    qz[v] = p[3 * v + 1] + p[3 * v + 2] * wz - cz;
                }
                const geom_t zmin = fmin(fmin(qz[0], qz[1]), qz[2]);
                const geom_t zmax = fmax(fmax(qz[0], qz[1]), qz[2]);
                if (zmax < -half_h || zmin > half_h)
                    continue;
                const geom_t area2 = (qx[1] - qx[0]) * (qz[2] - qz[0]) -
                                     (qz[1] - qz[0]) * (qx[2] - qx[0]);
                if (area2 == 0)
                    continue;
                touched = 1;
                /* edge functions e(p) = e0 + ex * pz - ez * px, >= 0 inside */
                geom_t e0[3], ex[3], ez[3];
                const geom_t sgn = area2 > 0 ? 1 : -1;
                for (int a = 0; a < 3; ++a) {
                    const int e = (a + 1) % 3;
                    const geom_t dx = qx[e] - qx[a], dz = qz[e] - qz[a];
                    ex[a] = sgn * dx;
                    ez[a] = sgn * dz;
                    e0[a] = sgn * (dz * qx[a] - dx * qz[a]);
                }
#if S >= 6
                /* the four corner samples inside: by convexity every sample is */
                if (inside(e0, ex, ez, x0, z0) && inside(e0, ex, ez, x1, z0) &&
                    inside(e0, ex, ez, x0, z1) && inside(e0, ex, ez, x1, z1)) {
                    full = 1;
                    break;
                }
                /* only the samples in the projection's bounding box (one
                 * sample of margin for rounding; the edge test decides) */
                const geom_t xmin = fmin(fmin(qx[0], qx[1]), qx[2]);
                const geom_t xmax = fmax(fmax(qx[0], qx[1]), qx[2]);
                const int ix0 = max(0, (int)floor(xmin * inv_w + centre) - 1);
                const int ix1 = min(S - 1, (int)ceil(xmax * inv_w + centre) + 1);
                const int iz0 = max(0, (int)floor(zmin * inv_h + centre) - 1);
                const int iz1 = min(S - 1, (int)ceil(zmax * inv_h + centre) + 1);
#else
                const int ix0 = 0, ix1 = S - 1, iz0 = 0, iz1 = S - 1;
#endif
                shade_triangle(shadow, e0, ex, ez, ix0, ix1, iz0, iz1, offset_x, offset_z);
            }
        }

        if (!touched) {
            row_out[jc] = w0[jc] * scale;
            continue;
        }
        if (full) {
            row_out[jc] = 0.0f;
            continue;
        }
        const float dxc = (float)(cx - wx);
        __global const float *mh = mu_h + (size_t)wc * scene_cols * S + jc * S;
        float acc = 0.0f;
        for (int iz = 0; iz < S; ++iz) {
            const float dz = dzc + (float)offset_z[iz];
            const float rz = d2 + dz * dz;
            float row = 0.0f;
            for (int ix = 0; ix < S; ++ix) {
                const int s = iz * S + ix;
                if (shadow[s >> 5] & (1u << (s & 31)))
                    continue;
                const float dx = dxc + (float)offset_x[ix];
                const float r2 = rz + dx * dx;
                row += mh[ix] / (r2 * r2);
            }
            acc += mv[iz] * row;
        }
        row_out[jc] = acc * scale;
    }
}
