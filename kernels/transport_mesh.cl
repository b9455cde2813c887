/* transport_mesh.cl - light-transport matrices A(p_o) for triangle-mesh
 * occluders, with the visibility integrated exactly over each cell.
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
 * with the cells and midpoint weights of transport_area.cl (L = S*S cells per
 * patch) and v_c(s, m) the fraction of cell s that wall pixel m sees past the
 * mesh.  The shadow of the mesh on the scene plane, seen from wall point W,
 * is the union of its triangles' central projections (a vertex (x, y, z)
 * projects to s x + (1 - s) W_x, s z + (1 - s) W_z, s = D / (D - y)).
 *
 * Exact area by a sweep in z.  On a horizontal line z = const the union is a
 * union of intervals, one per triangle the line crosses; sorted and merged,
 * their overlap with each cell column is exact.  As a function of z that
 * overlap is linear except at the events: the triangles' vertices, the
 * crossings of two triangles' edges, an edge crossing a cell column's side
 * (x = const), and the cell rows' ends.  The kernel collects the events in
 * the patch, sorts them, and evaluates one line at the middle of each slab
 * between consecutive events; its overlap times the slab's height is the
 * slab's exact shadowed area in each cell (the midpoint rule is exact for a
 * linear function).  Rounding (float, in coordinates relative to the patch
 * centre) is the only error, and the shadowed area is continuous in the
 * vertices, so A(p_o) is continuous in p_o, where point sampling is
 * piecewise constant.  Front- and back-facing triangles are all projected
 * for open meshes and triangle soups; of a closed orientable surface
 * (facing != 0) only those of one projected orientation are, since a line
 * through it crosses one of each.
 *
 * Interior patches of a closed surface.  The union U of one orientation's
 * projected triangles is bounded by the projections of the silhouette
 * edges, those between a kept triangle and one that is not (neighbour[],
 * from the host; -1 where a triangle has no neighbour across an edge, as
 * in every open mesh, and such an edge counts as silhouette).  A patch is
 * connected, so when a kept triangle has area in it and no silhouette edge
 * of its kept triangles meets it, the patch lies inside U: it is dark, with
 * no sweep.  A neighbour counts as kept only when its projected area has
 * the kept sign by more than rounding (ROBUST), so a doubtful edge sends the
 * patch to the sweep, never the other way.
 *
 * Culling.  The host orders the triangles into clusters of nearby triangles
 * (cluster_start) and the clusters into groups (group_start), and gives each
 * cluster and group its 3-D bounding box as projection coefficients (below).
 * The work-item keeps the clusters whose projected box reaches its patch row
 * (groups first), at most ROW_CAP of them (past that it walks all clusters
 * for every patch instead, with the same result); each patch then projects
 * only the triangles of kept clusters that reach it.  Culling decides which
 * triangles are tested, never the result.
 *
 * Capacity.  A patch keeps at most TRI_CAP triangles and EVENT_CAP events,
 * and a line at most PIECE_CAP disjoint shadow pieces; past any the work-item sets
 * that capacity's bit in overflow[0] (OVER_*) and the host recomputes the
 * batch with that capacity doubled (the result is then never used).
 *
 * Inputs (__global, read-only):
 *   wall_x  [wall_cols]              geom_t  wall-pixel centre x, metres
 *   wall_z  [wall_rows]              geom_t  wall-pixel centre z
 *   patch_x [scene_cols]             geom_t  patch centre x
 *   patch_z [scene_rows]             geom_t  patch centre z
 *   offset_x[S], offset_z[S]         geom_t  cell-centre offsets from the patch centre
 *   mu_h    [wall_cols][scene_cols*S] float  horizontal fall-off per cell column
 *   mu_v    [wall_rows][scene_rows*S] float  vertical fall-off per cell row
 *   proj    [C][n_tris][3][3]        geom_t  (s x, s z, 1 - s) per vertex,
 *                                            triangles in cluster order
 *   boxes   [C][n_clusters + n_groups][10] geom_t  per box (clusters, then
 *            groups): (s0 x0, s0 x1, s0 z0, s0 z1, 1 - s0,
 *                      s1 x0, s1 x1, s1 z0, s1 z1, 1 - s1)
 *            for the box [x0, x1] x [y0, y1] x [z0, z1], s0 = s(y0), s1 = s(y1):
 *            its projection from W lies in the box spanned by these corners
 *   cluster_start [n_clusters + 1]   int     first triangle of each cluster
 *   group_start   [n_groups + 1]     int     first cluster of each group
 *   facing        [n_tris]           char    +1 / -1: a closed surface's triangle,
 *                                            kept only where its projection has
 *                                            that orientation; 0: always kept
 *   neighbour     [n_tris][3]        int     the triangle across edge e (vertices
 *                                            e, e+1) of a closed surface, else -1
 *   unoccluded [M][N]                float   the sum without visibility
 *                                            (transport_unoccluded.cl), which
 *                                            the shadowed part is subtracted from
 * Scalars: distance D, half cell extents (half_cw, half_ch), scale = D^2 W H / L.
 * Output:
 *   out      [C][M][N]               float   row-major, M = wall_rows*wall_cols
 *   overflow [1]                     int     OVER_* bits of the capacities exceeded
 * Compile-time: S (cells per axis), ROW_CAP, TRI_CAP, EVENT_CAP, PIECE_CAP,
 *   GEOM_DOUBLE (0/1).
 */

#if GEOM_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double geom_t;
#else
typedef float geom_t;
#endif

#define MARGIN ((geom_t)1e-6)

/* bits of overflow[0]: which capacity a work-item ran out of */
#define OVER_TRIANGLES 1
#define OVER_EVENTS 2
#define OVER_PIECES 4

/* Bounding box [lo_x, hi_x] x [lo_z, hi_z] of box b's projection from (wx, wz). */
static void project_box(__global const geom_t *b, const geom_t wx, const geom_t wz,
                        geom_t *lo_x, geom_t *hi_x, geom_t *lo_z, geom_t *hi_z)
{
    *lo_x = fmin(b[0] + b[4] * wx, b[5] + b[9] * wx);
    *hi_x = fmax(b[1] + b[4] * wx, b[6] + b[9] * wx);
    *lo_z = fmin(b[2] + b[4] * wz, b[7] + b[9] * wz);
    *hi_z = fmax(b[3] + b[4] * wz, b[8] + b[9] * wz);
}

/* How the triangle (vx, vz) (relative coordinates, orientation sign sgn)
 * meets the patch [-hw, hw] x [-hh, hh]: 2 when it contains the patch, 0
 * when an edge's line separates them (no common area; with the bounding
 * boxes' test this is exact for two convex polygons), else 1. */
static int meets_patch(const float *vx, const float *vz, const float sgn, const float hw,
                       const float hh)
{
    int inside = 1;
    for (int e = 0; e < 3; ++e) {
        const int f = (e + 1) % 3;
        const float ex = sgn * (vx[f] - vx[e]), ez = sgn * (vz[f] - vz[e]);
        /* the edge function ex (pz - z_e) - ez (px - x_e) at the four corners */
        const float base = -ex * vz[e] + ez * vx[e];
        const float c0 = base + ex * -hh - ez * -hw, c1 = base + ex * -hh - ez * hw;
        const float c2 = base + ex * hh - ez * -hw, c3 = base + ex * hh - ez * hw;
        if (c0 <= 0 && c1 <= 0 && c2 <= 0 && c3 <= 0)
            return 0;
        inside &= c0 >= 0 && c1 >= 0 && c2 >= 0 && c3 >= 0;
    }
    return inside ? 2 : 1;
}

/* Length of [a0, a1] ∩ [b0, b1] (0 when they are disjoint). */
inline float overlap(float a0, float a1, float b0, float b1)
{
    return fmax(0.0f, fmin(a1, b1) - fmax(a0, b0));
}

/* Insert [a, b] (ends moving with z at slopes sa, sb) into the sorted
 * disjoint pieces (lo, hi; slopes slo, shi), merging what it touches; a
 * merged piece keeps the slope of the end that bounds it.  Returns the new
 * count, or -1 when PIECE_CAP would be exceeded. */
static int insert_piece(float *lo, float *hi, float *slo, float *shi, int n, float a, float b,
                        float sa, float sb)
{
    int i = 0;
    while (i < n && hi[i] < a)
        ++i;
    int j = i;
    while (j < n && lo[j] <= b) {
        if (lo[j] < a) {
            a = lo[j];
            sa = slo[j];
        }
        if (hi[j] > b) {
            b = hi[j];
            sb = shi[j];
        }
        ++j;
    }
    /* pieces i .. j-1 merge into [a, b] */
    const int shift = 1 - (j - i);
    if (n + shift > PIECE_CAP)
        return -1;
    if (shift > 0) {
        for (int k = n - 1; k >= j; --k) {
            lo[k + 1] = lo[k];
            hi[k + 1] = hi[k];
            slo[k + 1] = slo[k];
            shi[k + 1] = shi[k];
        }
    } else if (shift < 0) {
        for (int k = j; k < n; ++k) {
            lo[k + shift] = lo[k];
            hi[k + shift] = hi[k];
            slo[k + shift] = slo[k];
            shi[k + shift] = shi[k];
        }
    }
    lo[i] = a;
    hi[i] = b;
    slo[i] = sa;
    shi[i] = sb;
    return n + shift;
}

/* The integral over u in [-h, h] of clamp(f + sf u, c0, c1): c0 where the
 * line is left of the column, c1 where it is right of it, the line between.
 * The integral is even in sf, so sf is taken >= 0. */
static float clamped_integral(const float f, float sf, const float h, const float c0,
                              const float c1)
{
    sf = fabs(sf);
    if (f - sf * h >= c1)
        return 2 * h * c1;
    if (f + sf * h <= c0)
        return 2 * h * c0;
    if (sf == 0.0f)
        return 2 * h * f; /* between c0 and c1 throughout */
    const float inv = 1.0f / sf;
    const float u0 = clamp((c0 - f) * inv, -h, h), u1 = clamp((c1 - f) * inv, -h, h);
    return c0 * (u0 + h) + f * (u1 - u0) + 0.5f * sf * (u1 * u1 - u0 * u0) + c1 * (h - u1);
}

/* The integral over the slab z_mid - h .. z_mid + h of the overlap of the
 * piece [a + sa u, b + sb u] (u = z - z_mid; a <= b throughout the slab) with
 * the cell column [c0, c1]: the overlap of [a, b] with [c0, c1] is
 * clamp(b, c0, c1) - clamp(a, c0, c1), and each term integrates in closed
 * form. */
static float slab_overlap(const float a, const float sa, const float b, const float sb,
                          const float h, const float c0, const float c1)
{
    return clamped_integral(b, sb, h, c0, c1) - clamped_integral(a, sa, h, c0, c1);
}

/* Insert event z into the sorted events ev (dropped when outside the patch,
 * |z| > hh, or already there); -1 when EVENT_CAP would be exceeded. */
static int add_event(float *ev, int n, const float z, const float hh)
{
    if (n < 0 || z < -hh || z > hh)
        return n;
    int lo = 0, hi = n; /* the first event >= z */
    while (lo < hi) {
        const int mid = (lo + hi) / 2;
        if (ev[mid] < z)
            lo = mid + 1;
        else
            hi = mid;
    }
    if (lo < n && ev[lo] == z)
        return n;
    if (n == EVENT_CAP)
        return -1;
    for (int k = n; k > lo; --k)
        ev[k] = ev[k - 1];
    ev[lo] = z;
    return n + 1;
}

/* 1 when the bounding boxes of triangles (ax, az) and (bx, bz) overlap. */
static int boxes_meet(const float *ax, const float *az, const float *bx, const float *bz)
{
    return fmax(fmax(ax[0], ax[1]), ax[2]) > fmin(fmin(bx[0], bx[1]), bx[2]) &&
           fmax(fmax(bx[0], bx[1]), bx[2]) > fmin(fmin(ax[0], ax[1]), ax[2]) &&
           fmax(fmax(az[0], az[1]), az[2]) > fmin(fmin(bz[0], bz[1]), bz[2]) &&
           fmax(fmax(bz[0], bz[1]), bz[2]) > fmin(fmin(az[0], az[1]), az[2]);
}

/* The event where segments (xa, za)-(xb, zb) and (xc, zc)-(xd, zd) cross
 * (at interior points of both), appended by add_event. */
static int add_crossing(float *ev, int n, const float xa, const float za, const float xb,
                        const float zb, const float xc, const float zc, const float xd,
                        const float zd, const float hh)
{
    if (fmax(xa, xb) <= fmin(xc, xd) || fmax(xc, xd) <= fmin(xa, xb) ||
        fmax(za, zb) <= fmin(zc, zd) || fmax(zc, zd) <= fmin(za, zb))
        return n; /* the segments' boxes are apart */
    const float rx = xb - xa, rz = zb - za, sx = xd - xc, sz = zd - zc;
    const float den = rx * sz - rz * sx;
    if (den == 0)
        return n;
    const float t = ((xc - xa) * sz - (zc - za) * sx) / den;
    const float u = ((xc - xa) * rz - (zc - za) * rx) / den;
    if (t <= 0 || t >= 1 || u <= 0 || u >= 1)
        return n;
    return add_event(ev, n, za + t * rz, hh);
}

/* Twice the signed area of triangle p projected from (wx, wz), relative to
 * the patch centre (cx, cz), in the float arithmetic take_triangle uses; and
 * in *bound the size of its rounding (the products' magnitudes). */
static float projected_area2(__global const geom_t *p, const geom_t wx, const geom_t wz,
                             const geom_t cx, const geom_t cz, float *qx, float *qz, float *bound)
{
    for (int v = 0; v < 3; ++v) {
        qx[v] = (float)(p[3 * v] + p[3 * v + 2] * wx - cx);
        qz[v] = (float)(p[3 * v + 1] + p[3 * v + 2] * wz - cz);
    }
    const float a = (qx[1] - qx[0]) * (qz[2] - qz[0]), b = (qz[1] - qz[0]) * (qx[2] - qx[0]);
    *bound = fabs(a) + fabs(b);
    return a - b;
}

/* 1 unless the segment (x0, z0)-(x1, z1) surely misses the closed patch
 * [-hw, hw] x [-hh, hh] (apart boxes, or all four corners strictly on one
 * side of its line). */
static int segment_meets_patch(const float x0, const float z0, const float x1, const float z1,
                               const float hw, const float hh)
{
    if (fmax(x0, x1) < -hw || fmin(x0, x1) > hw || fmax(z0, z1) < -hh || fmin(z0, z1) > hh)
        return 0;
    const float ex = x1 - x0, ez = z1 - z0;
    const float base = -ex * z0 + ez * x0;
    const float c0 = base + ex * -hh - ez * -hw, c1 = base + ex * -hh - ez * hw;
    const float c2 = base + ex * hh - ez * -hw, c3 = base + ex * hh - ez * hw;
    return !((c0 > 0 && c1 > 0 && c2 > 0 && c3 > 0) || (c0 < 0 && c1 < 0 && c2 < 0 && c3 < 0));
}

/* A projected area counts as of the kept sign only beyond this multiple of
 * its rounding bound. */
#define ROBUST 1e-4f

#define TAKE_NONE 0
#define TAKE_FULL 1
#define TAKE_OVER 2

/* Project triangle p from (wx, wz) relative to the patch centre (cx, cz) and
 * append it to (vx, vz) when its projection has area in common with the
 * patch.  TAKE_FULL when it contains the patch, TAKE_OVER when TRI_CAP
 * triangles are already kept, else TAKE_NONE. */
static int take_triangle(__global const geom_t *p, const int index, const int facing,
                         const geom_t wx, const geom_t wz, const geom_t cx, const geom_t cz,
                         const float hw, const float hh, float (*vx)[3], float (*vz)[3],
                         int *tid, int *n_t, float *zlo, float *zhi)
{
    float qx[3], qz[3], bound;
    const float area2 = projected_area2(p, wx, wz, cx, cz, qx, qz, &bound);
    const float xmin = fmin(fmin(qx[0], qx[1]), qx[2]);
    const float xmax = fmax(fmax(qx[0], qx[1]), qx[2]);
    const float zmin = fmin(fmin(qz[0], qz[1]), qz[2]);
    const float zmax = fmax(fmax(qz[0], qz[1]), qz[2]);
    if (xmax <= -hw || xmin >= hw || zmax <= -hh || zmin >= hh)
        return TAKE_NONE;
    if (area2 == 0.0f || facing * area2 < 0)
        return TAKE_NONE; /* edge-on, or a closed surface's other side */
    const int meets = meets_patch(qx, qz, area2 > 0 ? 1.0f : -1.0f, hw, hh);
    if (meets == 0)
        return TAKE_NONE;
    if (meets == 2)
        return TAKE_FULL;
    if (*n_t == TRI_CAP)
        return TAKE_OVER;
    for (int v = 0; v < 3; ++v) {
        vx[*n_t][v] = qx[v];
        vz[*n_t][v] = qz[v];
    }
    tid[*n_t] = index;
    *zlo = fmin(*zlo, zmin);
    *zhi = fmax(*zhi, zmax);
    ++*n_t;
    return TAKE_NONE;
}

__kernel void transport_mesh(const int wall_cols, const int scene_cols, const int n_tris,
                             const int n_clusters, const int n_groups, const geom_t distance,
                             const geom_t half_cw, const geom_t half_ch, const float scale,
                             __global const geom_t *wall_x, __global const geom_t *wall_z,
                             __global const geom_t *patch_x, __global const geom_t *patch_z,
                             __global const geom_t *offset_x, __global const geom_t *offset_z,
                             __global const float *mu_h, __global const float *mu_v,
                             __global const geom_t *proj, __global const geom_t *boxes,
                             __global const int *cluster_start, __global const int *group_start,
                             __global const char *facing, __global const int *neighbour,
                             __global const float *unoccluded, __global float *out,
                             __global int *overflow)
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
    const geom_t half_w = half_cw * S, half_h = half_ch * S;
    const size_t first = (size_t)m * n_scene + (size_t)jr * scene_cols;
    __global float *row_out = out + (size_t)c * n_wall * n_scene + first;
    __global const geom_t *tri = proj + (size_t)c * n_tris * 9;
    __global const geom_t *box = boxes + (size_t)c * (n_clusters + n_groups) * 10;

    for (int j = 0; j < scene_cols; ++j)
        row_out[j] = unoccluded[first + j];

    /* the row's bounding box */
    const geom_t gx0 = fmin(patch_x[0], patch_x[scene_cols - 1]) - half_w - MARGIN;
    const geom_t gx1 = fmax(patch_x[0], patch_x[scene_cols - 1]) + half_w + MARGIN;
    const geom_t gz0 = cz - half_h - MARGIN, gz1 = cz + half_h + MARGIN;

    /* clusters that reach the row, with the x extents of their projections */
    int kept[ROW_CAP];
    geom_t kept_lo[ROW_CAP], kept_hi[ROW_CAP];
    int n_kept = 0, walk_all = 0;
    for (int g = 0; g < n_groups && !walk_all; ++g) {
        geom_t x0, x1, z0, z1;
        project_box(box + (size_t)(n_clusters + g) * 10, wx, wz, &x0, &x1, &z0, &z1);
        if (x1 < gx0 || x0 > gx1 || z1 < gz0 || z0 > gz1)
            continue;
        for (int k = group_start[g]; k < group_start[g + 1]; ++k) {
            project_box(box + (size_t)k * 10, wx, wz, &x0, &x1, &z0, &z1);
            if (x1 < gx0 || x0 > gx1 || z1 < gz0 || z0 > gz1)
                continue;
            if (n_kept == ROW_CAP) {
                walk_all = 1;
                break;
            }
            kept[n_kept] = k;
            kept_lo[n_kept] = x0;
            kept_hi[n_kept] = x1;
            ++n_kept;
        }
    }
    /* with no cluster reaching the row the patch loop finds nothing: W stays */
    const int n_walk = walk_all ? n_clusters : n_kept;

    /* the kept clusters' triangles that reach the row, with the x extents of
     * their projections, at most BIN_CAP (past that each patch walks the
     * kept clusters instead) */
    int bin[BIN_CAP];
    float bin_lo[BIN_CAP], bin_hi[BIN_CAP];
    int n_bin = 0, binned = !walk_all;
    for (int i = 0; i < n_kept && binned; ++i)
        for (int t = cluster_start[kept[i]]; t < cluster_start[kept[i] + 1]; ++t) {
            __global const geom_t *p = tri + (size_t)t * 9;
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
            if (n_bin == BIN_CAP) {
                binned = 0;
                break;
            }
            bin[n_bin] = t;
            bin_lo[n_bin] = (float)xlo - (float)MARGIN;
            bin_hi[n_bin] = (float)xhi + (float)MARGIN;
            ++n_bin;
        }

    const float d2 = (float)(distance * distance);
    const float dzc = (float)(cz - wz);
    __global const float *mv = mu_v + (size_t)wr * scene_rows * S + jr * S;
    const float hw = (float)half_w, hh = (float)half_h;
    const float hcw = (float)half_cw, hch = (float)half_ch;
    const float inv_cw = 1.0f / (2 * hcw);
    float cell_lo[S], cell_hi[S];
    for (int i = 0; i < S; ++i) {
        cell_lo[i] = (float)offset_x[i] - hcw;
        cell_hi[i] = (float)offset_x[i] + hcw;
    }

    for (int jc = 0; jc < scene_cols && n_walk > 0; ++jc) {
        const geom_t cx = patch_x[jc];
        /* the triangles that reach the patch, relative to its centre */
        float vx[TRI_CAP][3], vz[TRI_CAP][3];
        int tid[TRI_CAP];
        int n_t = 0, full = 0, over = 0;
        float zlo = INFINITY, zhi = -INFINITY;
        if (binned) {
            for (int i = 0; i < n_bin && !full && !over; ++i) {
                if (bin_hi[i] - cx < -half_w || bin_lo[i] - cx > half_w)
                    continue;
                const int r = take_triangle(tri + (size_t)bin[i] * 9, bin[i], facing[bin[i]], wx,
                                            wz, cx, cz, hw, hh, vx, vz, tid, &n_t, &zlo, &zhi);
                full = r == TAKE_FULL;
                over = r == TAKE_OVER;
            }
        }
        for (int i = 0; i < n_walk && !binned && !full && !over; ++i) {
            int k;
            if (walk_all) {
                k = i;
                geom_t x0, x1, z0, z1;
                project_box(box + (size_t)k * 10, wx, wz, &x0, &x1, &z0, &z1);
                if (x1 - cx < -half_w || x0 - cx > half_w || z1 < gz0 || z0 > gz1)
                    continue;
            } else {
                k = kept[i];
                if (kept_hi[i] - cx < -half_w || kept_lo[i] - cx > half_w)
                    continue;
            }
            for (int t = cluster_start[k]; t < cluster_start[k + 1] && !full && !over; ++t) {
                const int r = take_triangle(tri + (size_t)t * 9, t, facing[t], wx, wz, cx, cz,
                                            hw, hh, vx, vz, tid, &n_t, &zlo, &zhi);
                full = r == TAKE_FULL;
                over = r == TAKE_OVER;
            }
        }
        if (over) {
            atomic_or(overflow, OVER_TRIANGLES);
            return;
        }
        if (full) {
            row_out[jc] = 0.0f;
            continue;
        }
        if (n_t == 0)
            continue;

        /* inside a closed surface's shadow: no silhouette edge meets the patch */
        int rim = 0;
        for (int t = 0; t < n_t && !rim; ++t)
            for (int e = 0; e < 3 && !rim; ++e) {
                const int f = (e + 1) % 3;
                if (!segment_meets_patch(vx[t][e], vz[t][e], vx[t][f], vz[t][f], hw, hh))
                    continue; /* an edge away from the patch bounds nothing in it */
                const int u = neighbour[3 * tid[t] + e];
                rim = 1; /* silhouette, unless a kept neighbour lies across it */
                if (u >= 0) {
                    float ux[3], uz[3], bound;
                    const float area2 = projected_area2(tri + (size_t)u * 9, wx, wz, cx, cz, ux,
                                                        uz, &bound);
                    rim = !(facing[u] * area2 > ROBUST * bound);
                }
            }
        if (!rim) {
            row_out[jc] = 0.0f;
            continue;
        }

        /* each edge's dx/dz (0 for a horizontal edge, never used) */
        float edge_slope[TRI_CAP][3];
        for (int t = 0; t < n_t; ++t)
            for (int e = 0; e < 3; ++e) {
                const int f = (e + 1) % 3;
                const float dz = vz[t][f] - vz[t][e];
                edge_slope[t][e] = dz == 0.0f ? 0.0f : (vx[t][f] - vx[t][e]) / dz;
            }

        /* the events: every z inside the patch where the shadow's outline
         * can change course (vertices, crossings of two triangles' edges) or
         * a cell row ends */
        float ev[EVENT_CAP];
        int n_e = 0;
        for (int i = 0; i <= S && n_e >= 0; ++i)
            n_e = add_event(ev, n_e, i == S ? hh : -hh + i * (2 * hch), hh);
        for (int t = 0; t < n_t && n_e >= 0; ++t) {
            for (int e = 0; e < 3 && n_e >= 0; ++e)
                n_e = add_event(ev, n_e, vz[t][e], hh);
            for (int u = t + 1; u < n_t && n_e >= 0; ++u) {
                if (!boxes_meet(vx[t], vz[t], vx[u], vz[u]))
                    continue;
                for (int e = 0; e < 3 && n_e >= 0; ++e) {
                    const int f = (e + 1) % 3;
                    for (int g = 0; g < 3 && n_e >= 0; ++g) {
                        const int h = (g + 1) % 3;
                        n_e = add_crossing(ev, n_e, vx[t][e], vz[t][e], vx[t][f], vz[t][f],
                                           vx[u][g], vz[u][g], vx[u][h], vz[u][h], hh);
                    }
                }
            }
        }
        if (n_e < 0) {
            atomic_or(overflow, OVER_EVENTS);
            return;
        }
        /* Between consecutive events (add_event keeps them sorted) the shadow on a line is a fixed set of
         * pieces whose ends move linearly with z (each end on one edge):
         * taken on the slab's middle line with their slopes, their overlap
         * with each cell column integrates exactly over the slab
         * (slab_overlap). */
        const float dxc = (float)(cx - wx);
        __global const float *mh = mu_h + (size_t)wc * scene_cols * S + jc * S;
        float shadow = 0.0f, covered = 0.0f;
        int iz = -1;
        float weight[S];
        for (int q = 0; q + 1 < n_e; ++q) {
            const float z0 = ev[q], z1 = ev[q + 1];
            if (z1 <= z0)
                continue;
            const float z = 0.5f * (z0 + z1);
            if (z > zhi || z < zlo)
                continue;
            /* the cell row of the slab, and its cells' weights mu_h mu_v / r^4 */
            const int row = clamp((int)((z + hh) / (2 * hch)), 0, S - 1);
            if (row != iz) {
                iz = row;
                const float dz = dzc + (float)offset_z[iz];
                const float base = d2 + dz * dz;
                for (int ix = 0; ix < S; ++ix) {
                    const float dx = dxc + (float)offset_x[ix];
                    const float r2 = base + dx * dx;
                    weight[ix] = mv[iz] * mh[ix] / (r2 * r2);
                }
            }
            float lo[PIECE_CAP], hi[PIECE_CAP], slo[PIECE_CAP], shi[PIECE_CAP];
            int n_p = 0;
            for (int t = 0; t < n_t && n_p >= 0; ++t) {
                float a = INFINITY, b = -INFINITY, sa = 0.0f, sb = 0.0f;
                for (int e = 0; e < 3; ++e) {
                    const int f = (e + 1) % 3;
                    const float za = vz[t][e], zb = vz[t][f];
                    if ((za - z) * (zb - z) > 0 || za == zb)
                        continue;
                    const float slope = edge_slope[t][e];
                    const float x = vx[t][e] + (z - za) * slope;
                    if (x < a) {
                        a = x;
                        sa = slope;
                    }
                    if (x > b) {
                        b = x;
                        sb = slope;
                    }
                }
                if (b > a)
                    n_p = insert_piece(lo, hi, slo, shi, n_p, a, b, sa, sb);
            }
            if (n_p < 0) {
                atomic_or(overflow, OVER_PIECES);
                return;
            }
            float row_sum = 0.0f;
            const float h = 0.5f * (z1 - z0);
            for (int p = 0; p < n_p; ++p) {
                /* the cell columns the piece reaches within the slab */
                const float left = lo[p] - fabs(slo[p]) * h, right = hi[p] + fabs(shi[p]) * h;
                const int ix0 = max(0, (int)floor((left + hw) * inv_cw));
                const int ix1 = min(S - 1, (int)floor((right + hw) * inv_cw));
                for (int ix = ix0; ix <= ix1; ++ix) {
                    const float area = slab_overlap(lo[p], slo[p], hi[p], shi[p], h,
                                                    cell_lo[ix], cell_hi[ix]);
                    covered += area;
                    row_sum += weight[ix] * area;
                }
            }
            shadow += row_sum;
        }
        /* covered to rounding: the whole patch is dark */
        const int all_covered = covered >= (1 - 1e-6f) * (4 * hw * hh);
        row_out[jc] = all_covered ? 0.0f : row_out[jc] - shadow / (4 * hcw * hch);
    }
    for (int j = 0; j < scene_cols; ++j)
        row_out[j] = fmax(row_out[j], 0.0f) * scale;
}
