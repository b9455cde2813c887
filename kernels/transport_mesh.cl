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
 * The union by its outline.  Of the triangles a patch meets, those kept
 * are every triangle of an open mesh or soup (facing 0) and, of a closed
 * orientable surface (facing != 0), those of one projected orientation
 * (a line through a closed surface crosses one of each).  Oriented with
 * their projections counter-clockwise, the kept triangles' boundaries
 * add up to the outline: the edges with no kept neighbour across them
 * (neighbour[], from the host; -1 where a triangle has no neighbour, as in
 * every open mesh), since an edge between two kept triangles is run once
 * each way.  At a point, the number of kept triangles over it (its depth)
 * is that over the patch's left side on its line plus, left to right, one
 * less for every outline edge crossed that runs up (the triangle on its
 * left) and one more for one that runs down; the union is where the depth
 * is positive.  A triangle and its neighbour are classified by the same
 * float arithmetic, so every edge is counted from one side or from none.
 * Only the outline edges are stored, so the cost in a patch on a fine
 * mesh's rim follows the outline, not the triangles behind it.
 *
 * Exact area by a sweep in z.  As a function of z the union's overlap with
 * each cell column is linear except at the events: the outline edges' ends,
 * their crossings, the ends of the kept triangles' sections of the left
 * side (where an outline edge leaves or enters the patch there), and the
 * cell rows' ends; an edge crossing a cell column's side is integrated in
 * closed form (clamped_integral).  The kernel collects the events in the
 * patch, sorts them, and evaluates one line at the middle of each slab
 * between consecutive events; its overlap times the slab's height is the
 * slab's exact shadowed area in each cell (the midpoint rule is exact for a
 * linear function).  Rounding (float, in coordinates relative to the patch
 * centre) is the only error, and the shadowed area is continuous in the
 * vertices, so A(p_o) is continuous in p_o, where point sampling is
 * piecewise constant.  A patch that a kept triangle meets and no outline
 * edge does lies inside the union (it is connected): it is dark, with no
 * sweep; so is one that a kept triangle contains.

 * Culling.  The host orders the triangles into clusters of nearby triangles
 * (cluster_start) and the clusters into groups (group_start), and gives each
 * cluster and group its 3-D bounding box as projection coefficients (below).
 * The work-item keeps the clusters whose projected box reaches its patch row
 * (groups first), at most ROW_CAP of them (past that it walks all clusters
 * for every patch instead, with the same result); each patch then projects
 * only the triangles of kept clusters that reach it.  Culling decides which
 * triangles are tested, never the result.
 *
 * Capacity.  A patch keeps at most EDGE_CAP outline edges, LEFT_CAP
 * sections of its left side and EVENT_CAP events; past any the work-item
 * raises that capacity's slot of overflow[] (NEED_*) to the count it
 * needed (for events, an upper bound) and the host recomputes the batch
 * with the capacity grown to it (the result is then never used).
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
 *   overflow [3]                     int     per NEED_* slot, the largest count
 *                                            needed past its capacity (0: none)
 * Compile-time: S (cells per axis), ROW_CAP, BIN_CAP, EDGE_CAP, LEFT_CAP, EVENT_CAP,
 *   GEOM_DOUBLE (0/1).
 */

#if GEOM_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double geom_t;
#else
typedef float geom_t;
#endif

#define MARGIN ((geom_t)1e-6)

/* slots of overflow[]: the most outline edges, left-side sections and
 * events a work-item needed past EDGE_CAP, LEFT_CAP and EVENT_CAP */
#define NEED_EDGES 0
#define NEED_LEFT 1
#define NEED_EVENTS 2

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
 * |z| > hh, or already there).  *seen counts the events inside the patch
 * (repeats included, an upper bound of what is needed); *lost is set when
 * one is dropped because EVENT_CAP are already kept. */
static int add_event(float *ev, int n, const float z, const float hh, int *seen, int *lost)
{
    if (z < -hh || z > hh)
        return n;
    ++*seen;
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
    if (n == EVENT_CAP) {
        *lost = 1;
        return n;
    }
    for (int k = n; k > lo; --k)
        ev[k] = ev[k - 1];
    ev[lo] = z;
    return n + 1;
}

/* The event where segments (xa, za)-(xb, zb) and (xc, zc)-(xd, zd) cross
 * (at interior points of both), appended by add_event. */
static int add_crossing(float *ev, int n, const float xa, const float za, const float xb,
                        const float zb, const float xc, const float zc, const float xd,
                        const float zd, const float hh, int *seen, int *lost)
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
    return add_event(ev, n, za + t * rz, hh, seen, lost);
}

/* Twice the signed area of triangle p projected from (wx, wz), relative to
 * the patch centre (cx, cz), in the float arithmetic take_outline uses; and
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

/* 1 when a triangle whose projection has twice the signed area a2 is kept:
 * not edge-on, and of the kept orientation where it belongs to a closed
 * surface (facing != 0). */
inline int is_kept(const int facing, const float a2)
{
    return a2 != 0.0f && facing * a2 >= 0.0f;
}

#define TAKE_NONE 0
#define TAKE_FULL 1
#define TAKE_KEPT 2

/* Project triangle t from (wx, wz), relative to the patch centre (cx, cz);
 * where it is kept and has area in common with the patch, append what it
 * adds to the outline: its edges that meet the patch and have no kept
 * neighbour across them (neighbour[]), oriented with the triangle on their
 * left, to (bx0, bz0)-(bx1, bz1), and its section of the patch's left side
 * x = -hw, [left_lo, left_hi].  Past EDGE_CAP or LEFT_CAP the counts *n_b
 * and *n_l still grow, nothing more is stored (the caller reports them).
 * TAKE_FULL when the triangle contains the patch, TAKE_KEPT when taken,
 * else TAKE_NONE. */
static int take_outline(__global const geom_t *tri, const int t, __global const char *facing,
                        __global const int *neighbour, const geom_t wx, const geom_t wz,
                        const geom_t cx, const geom_t cz, const float hw, const float hh,
                        float *bx0, float *bz0, float *bx1, float *bz1, int *n_b,
                        float *left_lo, float *left_hi, int *n_l)
{
    float qx[3], qz[3], bound;
    const float area2 = projected_area2(tri + (size_t)t * 9, wx, wz, cx, cz, qx, qz, &bound);
    const float xmin = fmin(fmin(qx[0], qx[1]), qx[2]);
    const float xmax = fmax(fmax(qx[0], qx[1]), qx[2]);
    const float zmin = fmin(fmin(qz[0], qz[1]), qz[2]);
    const float zmax = fmax(fmax(qz[0], qz[1]), qz[2]);
    if (xmax <= -hw || xmin >= hw || zmax <= -hh || zmin >= hh)
        return TAKE_NONE;
    if (!is_kept(facing[t], area2))
        return TAKE_NONE; /* edge-on, or a closed surface's other side */
    const float sgn = area2 > 0 ? 1.0f : -1.0f;
    const int meets = meets_patch(qx, qz, sgn, hw, hh);
    if (meets == 0)
        return TAKE_NONE;
    if (meets == 2)
        return TAKE_FULL;
    for (int e = 0; e < 3; ++e) {
        const int f = (e + 1) % 3;
        if (!segment_meets_patch(qx[e], qz[e], qx[f], qz[f], hw, hh))
            continue; /* an edge away from the patch bounds nothing in it */
        const int u = neighbour[3 * t + e];
        if (u >= 0) {
            /* the same arithmetic as u's own projection: u is kept here exactly
             * when it is taken as a triangle, so the edge is left out from
             * both sides or kept from one */
            float ux[3], uz[3], ubound;
            const float area2_u =
                projected_area2(tri + (size_t)u * 9, wx, wz, cx, cz, ux, uz, &ubound);
            if (is_kept(facing[u], area2_u))
                continue;
        }
        if (*n_b < EDGE_CAP) {
            const int a = sgn > 0 ? e : f, b = sgn > 0 ? f : e;
            bx0[*n_b] = qx[a];
            bz0[*n_b] = qz[a];
            bx1[*n_b] = qx[b];
            bz1[*n_b] = qz[b];
        }
        ++*n_b;
    }
    /* the section of the line x = -hw inside the triangle */
    float lo = INFINITY, hi = -INFINITY;
    for (int e = 0; e < 3; ++e) {
        const int f = (e + 1) % 3;
        const float da = qx[e] + hw, db = qx[f] + hw;
        if (da == 0 && db == 0) {
            lo = fmin(lo, fmin(qz[e], qz[f]));
            hi = fmax(hi, fmax(qz[e], qz[f]));
        } else if (da * db <= 0) {
            const float z = qz[e] + (qz[f] - qz[e]) * (da / (da - db));
            lo = fmin(lo, z);
            hi = fmax(hi, z);
        }
    }
    if (hi > lo && hi > -hh && lo < hh) {
        if (*n_l < LEFT_CAP) {
            left_lo[*n_l] = lo;
            left_hi[*n_l] = hi;
        }
        ++*n_l;
    }
    return TAKE_KEPT;
}

/* The weighted shadow of the piece [a + sa u, b + sb u] of one slab
 * (u = z - z_mid in [-h, h]) over the cell columns it reaches (cells
 * [cell_lo, cell_hi], weights weight[]); its area is added to *covered. */
static float piece_shadow(const float a, const float sa, const float b, const float sb,
                          const float h, const float hw, const float inv_cw,
                          const float *cell_lo, const float *cell_hi, const float *weight,
                          float *covered)
{
    const float left = a - fabs(sa) * h, right = b + fabs(sb) * h;
    const int ix0 = max(0, (int)floor((left + hw) * inv_cw));
    const int ix1 = min(S - 1, (int)floor((right + hw) * inv_cw));
    float sum = 0.0f;
    for (int ix = ix0; ix <= ix1; ++ix) {
        const float area = slab_overlap(a, sa, b, sb, h, cell_lo[ix], cell_hi[ix]);
        *covered += area;
        sum += weight[ix] * area;
    }
    return sum;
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
        /* the outline of the kept triangles' union in the patch, relative to
         * its centre */
        float bx0[EDGE_CAP], bz0[EDGE_CAP], bx1[EDGE_CAP], bz1[EDGE_CAP];
        float left_lo[LEFT_CAP], left_hi[LEFT_CAP];
        int n_b = 0, n_l = 0, n_taken = 0, full = 0;
        if (binned) {
            for (int i = 0; i < n_bin && !full; ++i) {
                if (bin_hi[i] - cx < -half_w || bin_lo[i] - cx > half_w)
                    continue;
                const int r = take_outline(tri, bin[i], facing, neighbour, wx, wz, cx, cz, hw,
                                           hh, bx0, bz0, bx1, bz1, &n_b, left_lo, left_hi, &n_l);
                full = r == TAKE_FULL;
                n_taken += r == TAKE_KEPT;
            }
        }
        for (int i = 0; i < n_walk && !binned && !full; ++i) {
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
            for (int t = cluster_start[k]; t < cluster_start[k + 1] && !full; ++t) {
                const int r = take_outline(tri, t, facing, neighbour, wx, wz, cx, cz, hw, hh,
                                           bx0, bz0, bx1, bz1, &n_b, left_lo, left_hi, &n_l);
                full = r == TAKE_FULL;
                n_taken += r == TAKE_KEPT;
            }
        }
        if (full) {
            row_out[jc] = 0.0f;
            continue;
        }
        if (n_taken == 0)
            continue;
        if (n_b > EDGE_CAP || n_l > LEFT_CAP) {
            if (n_b > EDGE_CAP)
                atomic_max(overflow + NEED_EDGES, n_b);
            if (n_l > LEFT_CAP)
                atomic_max(overflow + NEED_LEFT, n_l);
            return;
        }
        /* no outline edge meets the patch: the union covers it (a kept
         * triangle has area in it, and the patch is connected) */
        if (n_b == 0) {
            row_out[jc] = 0.0f;
            continue;
        }

        /* the events: every z inside the patch where the union's outline can
         * change course (its edges' ends and crossings), where an edge
         * crosses the left side (a left section's end) or a cell row ends */
        float ev[EVENT_CAP];
        int n_e = 0, seen = 0, lost = 0;
        for (int i = 0; i <= S; ++i)
            n_e = add_event(ev, n_e, i == S ? hh : -hh + i * (2 * hch), hh, &seen, &lost);
        for (int i = 0; i < n_l; ++i) {
            n_e = add_event(ev, n_e, left_lo[i], hh, &seen, &lost);
            n_e = add_event(ev, n_e, left_hi[i], hh, &seen, &lost);
        }
        for (int i = 0; i < n_b; ++i) {
            n_e = add_event(ev, n_e, bz0[i], hh, &seen, &lost);
            n_e = add_event(ev, n_e, bz1[i], hh, &seen, &lost);
            for (int k = 0; k < i; ++k)
                n_e = add_crossing(ev, n_e, bx0[i], bz0[i], bx1[i], bz1[i], bx0[k], bz0[k],
                                   bx1[k], bz1[k], hh, &seen, &lost);
        }
        if (lost) {
            atomic_max(overflow + NEED_EVENTS, seen);
            return;
        }
        /* Between consecutive events the union on a line is a fixed sequence
         * of pieces whose ends move linearly with z, each on one outline
         * edge.  On the slab's middle line: the number of kept triangles
         * over the left side (its sections), then, left to right, the
         * outline's crossings, each changing that number by one (-1 where
         * the edge runs up, the triangle on its left); the union is where
         * it is positive, and each piece's overlap with each cell column
         * integrates exactly over the slab (slab_overlap). */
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
            int depth = 0;
            for (int i = 0; i < n_l; ++i)
                depth += left_lo[i] < z && z < left_hi[i];
            /* the outline's crossings right of the left side, sorted by x */
            float xs[EDGE_CAP], ss[EDGE_CAP];
            int ds[EDGE_CAP];
            int n_c = 0;
            for (int i = 0; i < n_b; ++i) {
                const float za = bz0[i], zb = bz1[i];
                if ((za - z) * (zb - z) >= 0)
                    continue;
                const float slope = (bx1[i] - bx0[i]) / (zb - za);
                const float x = bx0[i] + (z - za) * slope;
                if (x <= -hw)
                    continue;
                int k = n_c++;
                for (; k > 0 && xs[k - 1] > x; --k) {
                    xs[k] = xs[k - 1];
                    ss[k] = ss[k - 1];
                    ds[k] = ds[k - 1];
                }
                xs[k] = x;
                ss[k] = slope;
                ds[k] = zb > za ? -1 : 1;
            }
            if (depth <= 0 && n_c == 0)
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
            const float h = 0.5f * (z1 - z0);
            float a = -hw, sa = 0.0f;
            int inside = depth > 0;
            for (int k = 0; k < n_c; ++k) {
                depth += ds[k];
                if (!inside && depth > 0) {
                    a = xs[k];
                    sa = ss[k];
                    inside = 1;
                } else if (inside && depth <= 0) {
                    shadow += piece_shadow(a, sa, xs[k], ss[k], h, hw, inv_cw, cell_lo, cell_hi,
                                           weight, &covered);
                    inside = 0;
                }
            }
            if (inside)
                shadow += piece_shadow(a, sa, hw, 0.0f, h, hw, inv_cw, cell_lo, cell_hi, weight,
                                       &covered);
        }
        /* covered to rounding: the whole patch is dark */
        const int all_covered = covered >= (1 - 1e-6f) * (4 * hw * hh);
        row_out[jc] = all_covered ? 0.0f : row_out[jc] - shadow / (4 * hcw * hch);
    }
    for (int j = 0; j < scene_cols; ++j)
        row_out[j] = fmax(row_out[j], 0.0f) * scale;
}
