/* transport_mesh.cl - light-transport matrices A(p_o) for triangle-mesh
 * occluders, with the visibility integrated exactly over each cell.
 *
 * One work-item computes one patch row of A[c][m][:]; the work-group is the
 * scene's patch rows of one (m, c):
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
 * The union by its outline.  The kept triangles are every triangle of an
 * open mesh or soup (facing 0) and, of a closed orientable surface (facing
 * != 0), those of one projected orientation (a line through a closed
 * surface crosses one of each).  Oriented with their projections
 * counter-clockwise, their boundaries add up to the outline; an edge that
 * two kept triangles run opposite ways (they lie on its two sides) cancels.
 * For a closed surface the outline is its silhouette from W, for an open
 * sheet its silhouette folds (twice) and its border, for an isolated
 * triangle its three edges.  The number of kept triangles over a point
 * (its depth) is the outline's winding number about it: on a horizontal
 * line, one more for every outline edge crossed left to right that runs
 * down, one less for one that runs up, from 0 far to the left; the union
 * is where the depth is positive.  The work-group first classifies every
 * edge (edges[], from the host: each edge once, with its triangles) and
 * lists the outline in local memory, each edge classified once, so the
 * outline is closed whatever the rounding; each work-item then keeps the
 * outline edges that reach its row, and each patch those that meet it.
 * The cost in a patch follows the outline, not the triangles behind it: a
 * patch that no outline edge meets is dark where its depth is positive and
 * untouched where it is 0, with no sweep.

 * Exact area by a sweep in z.  As a function of z the union's overlap with
 * each cell column is linear except at the events: the patch's outline
 * edges' ends, their crossings, where they cross the patch's left side (the
 * depth there changes) and the cell rows' ends; an edge crossing a cell
 * column's side is integrated in closed form (clamped_integral).  The
 * kernel collects the events in the patch, sorts them, and evaluates one
 * line at the middle of each slab between consecutive events: the depth at
 * the left side (the row's outline edges crossed to its left), then the
 * patch's crossings left to right; each piece of positive depth, its ends
 * moving linearly with z on one edge each, overlaps each cell column by an
 * integral in closed form over the slab (slab_overlap).  Rounding (float,
 * in coordinates relative to the patch centre) is the only error, and the
 * shadowed area is continuous in the vertices, so A(p_o) is continuous in
 * p_o, where point sampling is piecewise constant.
 *
 * Capacity.  The work-group lists at most OUTLINE_CAP outline edges (local
 * memory), a row at most ROW_EDGE_CAP, a patch at most EDGE_CAP edges,
 * LEFT_CAP edges left of it that end within its height, and EVENT_CAP
 * events; past any the work-item raises that capacity's slot of
 * overflow[] (NEED_*) to the count it needed (for events, an upper bound),
 * goes on to measure the row's other patches, and the host recomputes the
 * batch with the capacity grown to it (the result is then never used).  A
 * patch's events are counted once its edges fit.
 *
 * Inputs (__global, read-only):
 *   wall_x  [wall_cols]              geom_t  wall-pixel centre x, metres
 *   wall_z  [wall_rows]              geom_t  wall-pixel centre z
 *   patch_x [scene_cols]             geom_t  patch centre x
 *   patch_z [scene_rows]             geom_t  patch centre z
 *   offset_x[S], offset_z[S]         geom_t  cell-centre offsets from the patch centre
 *   mu_h    [wall_cols][scene_cols*S] float  horizontal fall-off per cell column
 *   mu_v    [wall_rows][scene_rows*S] float  vertical fall-off per cell row
 *   proj    [C][n_tris][3][3]        geom_t  (s x, s z, 1 - s) per vertex
 *   edges   [n_edges][5]             int     (t, e, u, g, same): edge e (vertices
 *                                            e, e+1) of triangle t, which is edge
 *                                            g of triangle u across it, run the
 *                                            same way (same = 1) or not (-1);
 *                                            u = -1 where the edge has no one
 *                                            other triangle
 *   facing  [n_tris]                 char    +1 / -1: a closed surface's triangle,
 *                                            kept only where its projection has
 *                                            that orientation; 0: always kept
 *   unoccluded [M][N]                float   the sum without visibility
 *                                            (transport_unoccluded.cl), which
 *                                            the shadowed part is subtracted from
 * Scalars: distance D, half cell extents (half_cw, half_ch), scale = D^2 W H / L.
 * Output:
 *   out      [C][M][N]               float   row-major, M = wall_rows*wall_cols
 *   overflow [5]                     int     per NEED_* slot, the largest count
 *                                            needed past its capacity (0: none)
 * Local: the outline, OUTLINE_CAP x 4 geom_t.
 * Compile-time: S (cells per axis), OUTLINE_CAP, ROW_EDGE_CAP, EDGE_CAP,
 *   LEFT_CAP, EVENT_CAP, GEOM_DOUBLE (0/1).
 */

#if GEOM_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double geom_t;
#else
typedef float geom_t;
#endif

#define MARGIN ((geom_t)1e-6)

/* slots of overflow[]: the most outline edges (work-group, row, patch, left
 * of a patch) and events a work-item needed past OUTLINE_CAP, ROW_EDGE_CAP,
 * EDGE_CAP, LEFT_CAP and EVENT_CAP */
#define NEED_OUTLINE 0
#define NEED_ROW 1
#define NEED_EDGES 2
#define NEED_LEFT 3
#define NEED_EVENTS 4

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
static int add_crossing(float *ev, int n, float xa, float za, float xb, float zb, float xc,
                        float zc, float xd, float zd, const float hh, int *seen, int *lost)
{
    /* the two segments in a fixed order, so that the crossing's z rounds the
     * same whichever comes first (the outline's order is the work-group's,
     * which a GPU's atomics make vary from run to run) */
    if (xc < xa || (xc == xa && (zc < za || (zc == za && (xd < xb || (xd == xb && zd < zb)))))) {
        float t;
        t = xa, xa = xc, xc = t;
        t = za, za = zc, zc = t;
        t = xb, xb = xd, xd = t;
        t = zb, zb = zd, zd = t;
    }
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

/* Triangle t projected from (wx, wz): its vertices (qx, qz), absolute, and
 * whether it is kept (not edge-on, and of the kept orientation where it
 * belongs to a closed surface); *sgn the sign of its projected area. */
static int project_kept(__global const geom_t *tri, const int t, __global const char *facing,
                        const geom_t wx, const geom_t wz, geom_t *qx, geom_t *qz, int *sgn)
{
    /* a triangle's kept test runs once per edge, and the outline closes only
     * where every run agrees: this one inlined expression, compiled alike at
     * both call sites (FP_CONTRACT OFF cost 50 % of the kernel, noinline 25 %) */
    __global const geom_t *p = tri + (size_t)t * 9;
    for (int v = 0; v < 3; ++v) {
        qx[v] = p[3 * v] + p[3 * v + 2] * wx;
        qz[v] = p[3 * v + 1] + p[3 * v + 2] * wz;
    }
    const geom_t a2 = (qx[1] - qx[0]) * (qz[2] - qz[0]) - (qz[1] - qz[0]) * (qx[2] - qx[0]);
    *sgn = a2 > 0 ? 1 : -1;
    return a2 != 0 && facing[t] * a2 >= 0;
}

/* The change of depth crossing, left to right, an outline edge from z = za to
 * zb: one less where it runs up (its kept triangle on the left), one more
 * where it runs down. */
inline int crossing_sign(const float za, const float zb)
{
    return zb > za ? -1 : 1;
}

/* 1 when the half-open span of the segment's z contains z (exactly one end
 * at or below it), so that a line through a vertex of a chain crosses it
 * once where the chain passes through and an even number of times where it
 * turns back. */
inline int spans(const float za, const float zb, const float z)
{
    return (za <= z) != (zb <= z);
}

/* The depth at the patch's left side on the line z from the edges left of
 * the patch: base (those spanning its height) and the n ending within it
 * (z from za[i] to zb[i]). */
static int left_depth(int base, const float *za, const float *zb, const int n, const float z)
{
    for (int i = 0; i < n; ++i)
        if (spans(za[i], zb[i], z))
            base += crossing_sign(za[i], zb[i]);
    return base;
}

__kernel void transport_mesh(const int wall_cols, const int scene_cols, const int n_tris,
                             const int n_edges, const geom_t distance, const geom_t half_cw,
                             const geom_t half_ch, const float scale,
                             __global const geom_t *wall_x, __global const geom_t *wall_z,
                             __global const geom_t *patch_x, __global const geom_t *patch_z,
                             __global const geom_t *offset_x, __global const geom_t *offset_z,
                             __global const float *mu_h, __global const float *mu_v,
                             __global const geom_t *proj, __global const int *edges,
                             __global const char *facing, __global const float *unoccluded,
                             __global float *out, __global int *overflow)
{
    const int jr = get_global_id(0);
    const int m = get_global_id(1);
    const int c = get_global_id(2);
    const int lid = get_local_id(0);
    const int group = get_local_size(0);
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

    /* the outline from W, oriented with its kept triangle on the left */
    __local geom_t outline[OUTLINE_CAP * 4];
    __local int n_outline;
    if (lid == 0)
        n_outline = 0;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int i = lid; i < n_edges; i += group) {
        __global const int *edge = edges + 5 * i;
        const int t = edge[0], u = edge[2];
        geom_t qx[3], qz[3], ux[3], uz[3];
        int st, su = 1;
        const int kt = project_kept(tri, t, facing, wx, wz, qx, qz, &st);
        const int ku = u >= 0 && project_kept(tri, u, facing, wx, wz, ux, uz, &su);
        /* two kept triangles that run their edge opposite ways once oriented
         * lie on opposite sides of it: it cancels */
        if (kt && ku && st * su * edge[4] < 0)
            continue;
        for (int side = 0; side < 2; ++side) {
            if (!(side ? ku : kt))
                continue;
            /* the kept triangle's own edge, in its orientation */
            const int a = edge[side ? 3 : 1], b = (a + 1) % 3, sgn = side ? su : st;
            const int from = sgn > 0 ? a : b, to = sgn > 0 ? b : a;
            const int k = atomic_inc(&n_outline);
            if (k >= OUTLINE_CAP)
                continue;
            outline[4 * k] = side ? ux[from] : qx[from];
            outline[4 * k + 1] = side ? uz[from] : qz[from];
            outline[4 * k + 2] = side ? ux[to] : qx[to];
            outline[4 * k + 3] = side ? uz[to] : qz[to];
        }
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    const int n_out = n_outline;
    if (n_out > OUTLINE_CAP) {
        if (lid == 0)
            atomic_max(overflow + NEED_OUTLINE, n_out);
        return;
    }

    for (int j = 0; j < scene_cols; ++j)
        row_out[j] = unoccluded[first + j];

    /* the outline edges that reach the row */
    const geom_t gz0 = cz - half_h - MARGIN, gz1 = cz + half_h + MARGIN;
    int row_edge[ROW_EDGE_CAP];
    int n_r = 0;
    for (int i = 0; i < n_out; ++i) {
        const geom_t za = outline[4 * i + 1], zb = outline[4 * i + 3];
        if (fmax(za, zb) < gz0 || fmin(za, zb) > gz1)
            continue;
        if (n_r < ROW_EDGE_CAP)
            row_edge[n_r] = i;
        ++n_r;
    }
    if (n_r > ROW_EDGE_CAP) {
        atomic_max(overflow + NEED_ROW, n_r);
        return;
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

    /* no outline edge reaches the row: its depth is 0 (as far to the left) */
    for (int jc = 0; jc < scene_cols && n_r > 0; ++jc) {
        const geom_t cx = patch_x[jc];
        /* the row's outline edges relative to the patch centre: those that
         * meet the patch (the sweep's), and of the rest, those left of it
         * over the patch's height, which count in the depth at its left
         * side: a constant where they span the height, else listed */
        float bx0[EDGE_CAP], bz0[EDGE_CAP], bx1[EDGE_CAP], bz1[EDGE_CAP];
        float lz0[LEFT_CAP], lz1[LEFT_CAP]; /* only where it spans a line counts */
        int n_b = 0, n_l = 0, base = 0;
        for (int k = 0; k < n_r; ++k) {
            const int i = row_edge[k];
            const float x0 = (float)(outline[4 * i] - cx), z0 = (float)(outline[4 * i + 1] - cz);
            const float x1 = (float)(outline[4 * i + 2] - cx), z1 = (float)(outline[4 * i + 3] - cz);
            if (segment_meets_patch(x0, z0, x1, z1, hw, hh)) {
                if (n_b < EDGE_CAP) {
                    bx0[n_b] = x0;
                    bz0[n_b] = z0;
                    bx1[n_b] = x1;
                    bz1[n_b] = z1;
                }
                ++n_b;
                continue;
            }
            const float zlo = fmin(z0, z1), zhi = fmax(z0, z1);
            if (zhi <= -hh || zlo >= hh || zlo == zhi)
                continue; /* crosses no line of the patch */
            /* away from the patch, an edge over its height is on one side */
            const float zc = clamp(0.0f, zlo, zhi);
            if (x0 + (zc - z0) * ((x1 - x0) / (z1 - z0)) > 0.0f)
                continue; /* right of the patch */
            if (zlo <= -hh && zhi >= hh) {
                base += crossing_sign(z0, z1);
                continue;
            }
            if (n_l < LEFT_CAP) {
                lz0[n_l] = z0;
                lz1[n_l] = z1;
            }
            ++n_l;
        }
        if (n_b > EDGE_CAP || n_l > LEFT_CAP) {
            /* the rest of the row is still measured, for the count it reports */
            if (n_b > EDGE_CAP)
                atomic_max(overflow + NEED_EDGES, n_b);
            if (n_l > LEFT_CAP)
                atomic_max(overflow + NEED_LEFT, n_l);
            continue;
        }
        if (n_b == 0) {
            /* the depth is constant over the patch: dark or untouched */
            if (left_depth(base, lz0, lz1, n_l, 0.0f) > 0)
                row_out[jc] = 0.0f;
            continue;
        }

        /* the events */
        float ev[EVENT_CAP];
        int n_e = 0, seen = 0, lost = 0;
        for (int i = 0; i <= S; ++i)
            n_e = add_event(ev, n_e, i == S ? hh : -hh + i * (2 * hch), hh, &seen, &lost);
        for (int i = 0; i < n_b; ++i) {
            n_e = add_event(ev, n_e, bz0[i], hh, &seen, &lost);
            n_e = add_event(ev, n_e, bz1[i], hh, &seen, &lost);
            const float da = bx0[i] + hw, db = bx1[i] + hw;
            if (da * db < 0)
                n_e = add_event(ev, n_e, bz0[i] + (bz1[i] - bz0[i]) * (da / (da - db)), hh, &seen,
                                &lost);
            for (int k = 0; k < i; ++k)
                n_e = add_crossing(ev, n_e, bx0[i], bz0[i], bx1[i], bz1[i], bx0[k], bz0[k],
                                   bx1[k], bz1[k], hh, &seen, &lost);
        }
        if (lost) {
            atomic_max(overflow + NEED_EVENTS, seen);
            continue;
        }
        const float dxc = (float)(cx - wx);
        __global const float *mh = mu_h + (size_t)wc * scene_cols * S + jc * S;
        float shadow = 0.0f, covered = 0.0f;
        int iz = -1;
        float weight[S];
        /* the patch's edges by their crossing's x on the last line, each
         * line's order sorted from the last one's: between two lines only
         * the edges that start, end or cross at the events in between move */
        int order[EDGE_CAP];
        float slope[EDGE_CAP], key[EDGE_CAP];
        for (int i = 0; i < n_b; ++i) {
            order[i] = i;
            slope[i] = bz1[i] == bz0[i] ? 0.0f : (bx1[i] - bx0[i]) / (bz1[i] - bz0[i]);
        }
        for (int q = 0; q + 1 < n_e; ++q) {
            const float z0 = ev[q], z1 = ev[q + 1];
            if (z1 <= z0)
                continue;
            const float z = 0.5f * (z0 + z1);
            /* the depth at the left side: the edges crossed left of it, those
             * away from the patch here, the patch's own below (each edge's
             * crossing computed once, so it counts on one side) */
            int depth = left_depth(base, lz0, lz1, n_l, z);
            /* the patch's crossings right of the left side, sorted by x (the
             * others keyed to either end: left of it, counted in the depth;
             * not on this line) */
            int n_c = 0;
            for (int p = 0; p < n_b; ++p) {
                const int i = order[p];
                float x = INFINITY;
                if (spans(bz0[i], bz1[i], z)) {
                    x = bx0[i] + (z - bz0[i]) * slope[i];
                    if (x <= -hw) {
                        depth += crossing_sign(bz0[i], bz1[i]);
                        x = -INFINITY;
                    } else {
                        ++n_c;
                    }
                }
                key[i] = x;
                int k = p;
                for (; k > 0 && key[order[k - 1]] > x; --k)
                    order[k] = order[k - 1];
                order[k] = i;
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
            for (int p = 0; p < n_b; ++p) {
                const int i = order[p];
                if (!(key[i] > -INFINITY))
                    continue;
                if (key[i] == INFINITY)
                    break;
                depth += crossing_sign(bz0[i], bz1[i]);
                if (!inside && depth > 0) {
                    a = key[i];
                    sa = slope[i];
                    inside = 1;
                } else if (inside && depth <= 0) {
                    shadow += piece_shadow(a, sa, key[i], slope[i], h, hw, inv_cw, cell_lo,
                                           cell_hi, weight, &covered);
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
