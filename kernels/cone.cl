/* Cone-Voronoi labeling (seed 002 §4.4 and supplemental §3).
 *
 * Label square (i, j) of a slice gets the site s minimising d_P(s)(s, c) over
 * all sites, c = its center, with the lexicographic tie-break of eq. (4) (the
 * smaller site index wins; the host sorts sites in a global order).
 *
 * Coordinates are fixed-point integers (units of label/1024) so that c - s is
 * exact and the same whatever block a label is computed in; distances are
 * max_f g_f . (c - s) with per-site facet gauges g_f = n_f / alpha_f already
 * scaled to those units.  FP_CONTRACT is off: no FMA, identical rounding
 * everywhere.
 *
 * Compile-time: NF (facets per site), NBIG (facets of the big cone), TILE
 * (labels per tile side), SUPER (tiles per super tile side), SUB (labels per
 * sub-tile side), MAXC / MAXS / MAXB (candidates kept per tile / super tile /
 * sub-tile).
 */
#pragma OPENCL FP_CONTRACT OFF

#define LABEL_UNITS 1024
#define HALF_UNITS 512

/* Maximum, minimum and absolute value by comparison: what fmax, fmin and fabs
 * give for the values here (never NaN; a zero's sign aside, which no
 * comparison sees), and inlined, where PoCL calls its builtins (a call per
 * facet in the innermost loops); floor likewise. */
inline float max_f(float a, float b) { return a > b ? a : b; }
inline float min_f(float a, float b) { return a < b ? a : b; }
inline float abs_f(float a) { return a < 0.0f ? -a : a; }
inline int floor_i(float v) { int t = (int)v; return t - ((float)t > v); }     /* floor, as an int */

inline float site_dist(__global const float4 *g, float dx, float dy, float dz)
{
    float m = -INFINITY;
    for (int f = 0; f < NF; ++f) {
        float4 q = g[f];
        m = max_f(m, q.x * dx + q.y * dy + q.z * dz);
    }
    return m;
}

inline int label_coord(int gi) { return gi * LABEL_UNITS + HALF_UNITS; }

/* Bounds of d over the label centers of a rectangle [cx0, cx1] x [cy0, cy1]:
 * each facet's linear function g . (c - s) ranges over center +- (|g.x| hx +
 * |g.y| hy); lo = max_f of the facets' minima (d is their maximum), hi = the
 * largest maximum (d is convex, so at most its largest value at a corner).
 * Rounding is covered by slack() where the bounds are compared. */
inline float2 site_bounds(__global const float4 *g, int4 s, int cx0, int cx1, int cy0, int cy1, int cz)
{
    float mx = 0.5f * (float)((cx0 - s.x) + (cx1 - s.x)), hx = 0.5f * (float)(cx1 - cx0);
    float my = 0.5f * (float)((cy0 - s.y) + (cy1 - s.y)), hy = 0.5f * (float)(cy1 - cy0);
    float dz = (float)(cz - s.z);
    float lo = -INFINITY, hi = -INFINITY;
    for (int f = 0; f < NF; ++f) {
        float4 q = g[f];
        float v = q.x * mx + q.y * my + q.z * dz;
        float r = abs_f(q.x) * hx + abs_f(q.y) * hy;
        lo = max_f(lo, v - r);
        hi = max_f(hi, v + r);
    }
    return (float2)(lo, hi);
}

/* Candidate lists, in two levels.  A tile's list holds every site whose lower
 * bound over the tile's label centers is <= the smallest upper bound of any
 * site (supplemental §3.2-3.3, made per tile): no other site can be nearest
 * for a label of the tile.  Super tiles (SUPER x SUPER tiles) walk the search
 * list Σ from their base cell; tiles filter their super tile's list.  A list
 * that overflows is marked -1 and its users walk Σ themselves. */

inline float slack(float v) { return 1e-4f * (1.0f + abs_f(v)); }

/* Lower bound of d_P(s)(s, c) over the sites s of a coarse cell and the label
 * centers c of a rectangle: every site's cone lies inside the big cone (gauges
 * gbig, supplemental §3.3), whose distance is smaller; its linear facets are
 * bounded below over the box (rectangle - cell) axis by axis. */
inline float cell_lower(__constant float4 *gbig, int3 c, int4 lo, float cf,
                        int cx0, int cx1, int cy0, int cy1, int cz)
{
    float x0 = (float)cx0 - (float)(lo.x + c.x + 1) * cf, x1 = (float)cx1 - (float)(lo.x + c.x) * cf;
    float y0 = (float)cy0 - (float)(lo.y + c.y + 1) * cf, y1 = (float)cy1 - (float)(lo.y + c.y) * cf;
    float z0 = (float)cz - (float)(lo.z + c.z + 1) * cf, z1 = (float)cz - (float)(lo.z + c.z) * cf;
    float best = -INFINITY;
    for (int f = 0; f < NBIG; ++f) {
        float4 q = gbig[f];
        best = max_f(best, min_f(q.x * x0, q.x * x1) + min_f(q.y * y0, q.y * y1) + min_f(q.z * z0, q.z * z1));
    }
    return best;
}

/* Table cell of a search-list entry from a rectangle's base cell, or -1 outside the table. */
inline int sigma_cell(int4 off, int cx0, int cy0, int cz, int4 lo, float cf, int ncx, int ncy, int ncz, int3 *c)
{
    c->x = floor_i((float)cx0 / cf) - lo.x + off.x;
    c->y = floor_i((float)cy0 / cf) - lo.y + off.y;
    c->z = floor_i((float)cz / cf) - lo.z + off.z;
    if (c->x < 0 || c->y < 0 || c->z < 0 || c->x >= ncx || c->y >= ncy || c->z >= ncz) return -1;
    return (c->z * ncy + c->y) * ncx + c->x;
}

#define CELL_ARGS __global const int *cell_start, const int ncx, const int ncy, const int ncz, \
                  __constant float4 *gbig, const int4 lo, const float cf
#define CELL_PASS cell_start, ncx, ncy, ncz, gbig, lo, cf

/* The sites that can be nearest for some label center of the rectangle,
 * walking the search list Σ (sorted by a lower bound over every rectangle of
 * its size, so the walk stops once that bound passes the best upper bound).
 * Writes at most cap sites sorted by lower bound (already less its slack) and
 * returns their count, or -1 on overflow. */
inline int collect(__global const int4 *pos, __global const float4 *gauge, CELL_ARGS,
                   __global const int4 *sig, __global const float *sig_lo, const int nsig,
                   int cx0, int cx1, int cy0, int cy1, int cz,
                   __global int *out, __global float *out_lo, int cap)
{
    float best_hi = INFINITY;
    int n = 0;
    for (int k = 0; k < nsig; ++k) {
        float limit = best_hi + slack(best_hi);
        if (sig_lo[k] > limit) break;
        int3 c;
        int ci = sigma_cell(sig[k], cx0, cy0, cz, lo, cf, ncx, ncy, ncz, &c);
        if (ci < 0 || cell_lower(gbig, c, lo, cf, cx0, cx1, cy0, cy1, cz) - slack(limit) > limit) continue;
        for (int s = cell_start[ci]; s < cell_start[ci + 1]; ++s) {
            float2 b = site_bounds(gauge + s * NF, pos[s], cx0, cx1, cy0, cy1, cz);
            best_hi = min_f(best_hi, b.y);
            float l = b.x - slack(b.x);
            if (l <= best_hi + slack(best_hi)) {
                if (n >= cap) return -1;
                out[n] = s;
                out_lo[n] = l;
                ++n;
            }
        }
    }
    /* Keep those under the final limit, sorted by lower bound (insertion). */
    float limit = best_hi + slack(best_hi);
    int m = 0;
    for (int k = 0; k < n; ++k) {
        float l = out_lo[k];
        int s = out[k];
        if (l > limit) continue;
        int j = m++;
        while (j > 0 && out_lo[j - 1] > l) { out_lo[j] = out_lo[j - 1]; out[j] = out[j - 1]; --j; }
        out_lo[j] = l;
        out[j] = s;
    }
    return m;
}

__kernel void cone_super(const int gi0, const int gj0, const int bw, const int bh, const int stiles_x,
                         const int nst, const int cz,
                         __global const int4 *pos, __global const float4 *gauge, CELL_ARGS,
                         __global const int4 *sig, __global const float *sig_lo, const int nsig,
                         __global int *scand, __global float *scand_lo, __global int *scand_n)
{
    int t = get_global_id(0);
    if (t >= nst) return;
    int ext = SUPER * TILE;
    int i0 = (t % stiles_x) * ext, j0 = (t / stiles_x) * ext;
    int i1 = min(i0 + ext, bw) - 1, j1 = min(j0 + ext, bh) - 1;
    scand_n[t] = collect(pos, gauge, CELL_PASS, sig, sig_lo, nsig,
                         label_coord(gi0 + i0), label_coord(gi0 + i1), label_coord(gj0 + j0), label_coord(gj0 + j1),
                         cz, scand + t * MAXS, scand_lo + t * MAXS, MAXS);
}

__kernel void cone_candidates(const int gi0, const int gj0, const int bw, const int bh, const int tiles_x,
                              const int ntiles, const int cz,
                              __global const int4 *pos, __global const float4 *gauge, CELL_ARGS,
                              __global const int4 *sig, __global const float *sig_lo, const int nsig,
                              __global const int *scand, __global const int *scand_n,
                              __global int *cand, __global float *cand_lo, __global int *cand_n)
{
    int t = get_global_id(0);
    if (t >= ntiles) return;
    int tx = t % tiles_x, ty = t / tiles_x;
    int stiles_x = (tiles_x + SUPER - 1) / SUPER;
    int st = (ty / SUPER) * stiles_x + tx / SUPER;
    int i0 = tx * TILE, j0 = ty * TILE;
    int i1 = min(i0 + TILE, bw) - 1, j1 = min(j0 + TILE, bh) - 1;
    int cx0 = label_coord(gi0 + i0), cx1 = label_coord(gi0 + i1);
    int cy0 = label_coord(gj0 + j0), cy1 = label_coord(gj0 + j1);
    int sn = scand_n[st];
    __global int *out = cand + t * MAXC;
    __global float *out_lo = cand_lo + t * MAXC;
    if (sn < 0) {          /* the super tile overflowed (dense sites): walk Σ for this tile */
        cand_n[t] = collect(pos, gauge, CELL_PASS, sig, sig_lo, nsig, cx0, cx1, cy0, cy1, cz, out, out_lo, MAXC);
        return;
    }
    __global const int *slist = scand + st * MAXS;
    float lo_of[MAXS];
    float best_hi = INFINITY;
    for (int k = 0; k < sn; ++k) {
        int s = slist[k];
        float2 b = site_bounds(gauge + s * NF, pos[s], cx0, cx1, cy0, cy1, cz);
        lo_of[k] = b.x;
        best_hi = min_f(best_hi, b.y);
    }
    float limit = best_hi + slack(best_hi);
    /* Keep the survivors sorted by lower bound (insertion), so labels can stop early. */
    int n = 0;
    for (int k = 0; k < sn; ++k) {
        float l = lo_of[k] - slack(lo_of[k]);
        if (l > limit) continue;
        if (n == MAXC) { n = MAXC + 1; break; }
        int m = n++;
        while (m > 0 && out_lo[m - 1] > l) { out_lo[m] = out_lo[m - 1]; out[m] = out[m - 1]; --m; }
        out_lo[m] = l;
        out[m] = slist[k];
    }
    cand_n[t] = n <= MAXC ? n : -1;
}

/* Sub-tiles (SUB x SUB labels) filter their tile's list the same way, so most
 * labels away from a cell wall have a single candidate and need no distance at
 * all.  A sub-tile whose tile overflowed, or whose own list would exceed MAXB,
 * is marked -1: its labels use the tile's list (or walk Σ). */
__kernel void cone_subtiles(const int gi0, const int gj0, const int bw, const int bh, const int tiles_x,
                            const int subs_x, const int nsubs, const int cz,
                            __global const int4 *pos, __global const float4 *gauge,
                            __global const int *cand, __global const int *cand_n,
                            __global int *sub, __global float *sub_lo, __global int *sub_n)
{
    int u = get_global_id(0);
    if (u >= nsubs) return;
    int ux = u % subs_x, uy = u / subs_x;
    int i0 = ux * SUB, j0 = uy * SUB;
    int t = (j0 / TILE) * tiles_x + i0 / TILE;
    int n = cand_n[t];
    if (n < 0 || i0 >= bw || j0 >= bh) { sub_n[u] = -1; return; }
    if (n == 1) { sub[u * MAXB] = cand[t * MAXC]; sub_n[u] = 1; return; }
    int i1 = min(i0 + SUB, bw) - 1, j1 = min(j0 + SUB, bh) - 1;
    int cx0 = label_coord(gi0 + i0), cx1 = label_coord(gi0 + i1);
    int cy0 = label_coord(gj0 + j0), cy1 = label_coord(gj0 + j1);
    __global const int *list = cand + t * MAXC;
    float best_hi = INFINITY;
    for (int k = 0; k < n; ++k)
        best_hi = min_f(best_hi, site_bounds(gauge + list[k] * NF, pos[list[k]], cx0, cx1, cy0, cy1, cz).y);
    float limit = best_hi + slack(best_hi);
    __global int *out = sub + u * MAXB;
    __global float *out_lo = sub_lo + u * MAXB;
    int m = 0;
    for (int k = 0; k < n; ++k) {      /* the bounds again: cheaper than a private array per work-item */
        float lo_k = site_bounds(gauge + list[k] * NF, pos[list[k]], cx0, cx1, cy0, cy1, cz).x;
        float l = lo_k - slack(lo_k);
        if (l > limit) continue;
        if (m == MAXB) { sub_n[u] = -1; return; }
        int j = m++;
        while (j > 0 && out_lo[j - 1] > l) { out_lo[j] = out_lo[j - 1]; out[j] = out[j - 1]; --j; }
        out_lo[j] = l;
        out[j] = list[k];
    }
    sub_n[u] = m;
}

/* Nearest site of one label among a list, eq. (4): smaller distance, then smaller index. */
inline void consider(__global const int4 *pos, __global const float4 *gauge, int s,
                     int cx, int cy, int cz, float *best, int *best_s)
{
    int4 p = pos[s];
    float d = site_dist(gauge + s * NF, (float)(cx - p.x), (float)(cy - p.y), (float)(cz - p.z));
    if (d < *best || (d == *best && s < *best_s)) {
        *best = d;
        *best_s = s;
    }
}

#if ITEM == 8
/* cone_labels on a CPU device (ITEM 8, a whole sub-tile per work-item) for a sub-tile with a list:
 * candidate by candidate, each row of eight labels at once (float8: PoCL's loop over one work-item
 * is not vectorized for it), the best distance and site per label kept in private rows.  The same
 * labels as consider() label by label: the winner is the smallest distance, then the smallest index,
 * whatever the order; a candidate is taken while its lower bound is at most some label's best, and
 * a label whose best is under a candidate's lower bound can take nothing from it. */
inline void label_rows8(__global const int4 *pos, __global const float4 *gauge, __global const int *list,
                        __global const float *lo_b, int n, int gi0, int gj0, int i0, int j0, int i1, int j1,
                        int cz, int bw, __global int *labels)
{
    float8 best[SUB];
    int8 best_s[SUB];
    int8 lane = (int8)(0, 1, 2, 3, 4, 5, 6, 7);
    int8 cx = (int8)(label_coord(gi0 + i0)) + lane * LABEL_UNITS;
    float8 unused = select((float8)(INFINITY), (float8)(-INFINITY), lane >= (int8)(i1 - i0));
    int rows = j1 - j0;
    for (int r = 0; r < rows; ++r) {
        best[r] = unused;               /* -inf outside the grid: never taken, no bound */
        best_s[r] = (int8)(0x7fffffff);
    }
    float worst = INFINITY;
    for (int k = 0; k < n && lo_b[k] <= worst; ++k) {
        int s = list[k];
        int4 p = pos[s];
        __global const float4 *g = gauge + s * NF;
        float8 dx = convert_float8(cx - (int8)(p.x));
        float dz = (float)(cz - p.z);
        float8 top = (float8)(-INFINITY);
        for (int r = 0; r < rows; ++r) {
            float dy = (float)(label_coord(gj0 + j0 + r) - p.y);
            float8 m = (float8)(-INFINITY);
            for (int f = 0; f < NF; ++f) {
                float4 q = g[f];
                float8 v = q.x * dx + (float8)(q.y * dy) + (float8)(q.z * dz);
                m = select(v, m, m > v);                            /* max_f(m, v) */
            }
            int8 take = (m < best[r]) | ((m == best[r]) & ((int8)(s) < best_s[r]));
            best[r] = select(best[r], m, take);
            best_s[r] = select(best_s[r], (int8)(s), take);
            top = select(best[r], top, top > best[r]);
        }
        float4 t4 = select(top.hi, top.lo, top.lo > top.hi);
        float2 t2 = select(t4.hi, t4.lo, t4.lo > t4.hi);
        worst = t2.x > t2.y ? t2.x : t2.y;
    }
    for (int r = 0; r < rows; ++r) {
        __global int *out = labels + (j0 + r) * bw + i0;
        if (i1 - i0 == 8) {
            vstore8(best_s[r], 0, out);
        } else {
            int tmp[8];
            vstore8(best_s[r], 0, tmp);
            for (int i = 0; i < i1 - i0; ++i) out[i] = tmp[i];
        }
    }
}
#endif

/* One work-item per ITEM x ITEM labels of a sub-tile (ITEM divides SUB): on a CPU device a whole
 * sub-tile, whose list is then read once for all its labels, and a sub-tile with a single candidate
 * written without a distance, in one loop; on a GPU one label (work-items by the thousand). */
__kernel void cone_labels(const int gi0, const int gj0, const int bw, const int bh, const int tiles_x,
                          const int cz, __global const int4 *pos, __global const float4 *gauge, CELL_ARGS,
                          __global const int4 *sig, __global const float *sig_lo, const int nsig,
                          __global const int *cand, __global const float *cand_lo, __global const int *cand_n,
                          const int subs_x, const int nsubs, __global const int *sub, __global const float *sub_lo,
                          __global const int *sub_n, __global int *labels)
{
    const int side = SUB / ITEM;                    /* work-items per sub-tile side */
    int g = get_global_id(0);
    int u = g / (side * side), r = g % (side * side);
    if (u >= nsubs) return;
    int i0 = (u % subs_x) * SUB + (r % side) * ITEM, j0 = (u / subs_x) * SUB + (r / side) * ITEM;
    if (i0 >= bw || j0 >= bh) return;
    int i1 = min(i0 + ITEM, bw), j1 = min(j0 + ITEM, bh);
    int t = (j0 / TILE) * tiles_x + i0 / TILE;
    int n = sub_n[u];
    __global const int *list = sub + u * MAXB;
    __global const float *lo_b = sub_lo + u * MAXB;
    if (n < 0) {           /* the sub-tile's list overflowed: the tile's */
        n = cand_n[t];
        list = cand + t * MAXC;
        lo_b = cand_lo + t * MAXC;
    }
    if (n == 1) {          /* only one site can be nearest anywhere in the (sub-)tile: no distance to compare */
        int s = list[0];
        for (int j = j0; j < j1; ++j)
            for (int i = i0; i < i1; ++i)
                labels[j * bw + i] = s;
        return;
    }
#if ITEM == 8
    if (n > 0) {
        label_rows8(pos, gauge, list, lo_b, n, gi0, gj0, i0, j0, i1, j1, cz, bw, labels);
        return;
    }
#endif
    for (int j = j0; j < j1; ++j) {
        int cy = label_coord(gj0 + j);
        for (int i = i0; i < i1; ++i) {
            int cx = label_coord(gi0 + i);
            float best = INFINITY;
            int best_s = 0x7fffffff;
            if (n >= 0) {
                /* Sorted by a lower bound of d over the (sub-)tile (already less its slack):
                 * once it exceeds the best distance, no later site can win or tie. */
                for (int k = 0; k < n && lo_b[k] <= best; ++k)
                    consider(pos, gauge, list[k], cx, cy, cz, &best, &best_s);
            } else {
                /* The tile's list overflowed: walk Σ from the tile's base cell for this label alone. */
                int cx0 = label_coord(gi0 + (i / TILE) * TILE), cy0 = label_coord(gj0 + (j / TILE) * TILE);
                for (int k = 0; k < nsig && sig_lo[k] <= best + slack(best); ++k) {
                    int3 c;
                    int ci = sigma_cell(sig[k], cx0, cy0, cz, lo, cf, ncx, ncy, ncz, &c);
                    if (ci < 0 || cell_lower(gbig, c, lo, cf, cx, cx, cy, cy, cz) - slack(best) > best) continue;
                    for (int s = cell_start[ci]; s < cell_start[ci + 1]; ++s)
                        consider(pos, gauge, s, cx, cy, cz, &best, &best_s);
                }
            }
            labels[j * bw + i] = best_s;
        }
    }
}

/* Reference: every label against every site of the table. */
__kernel void cone_brute(const int gi0, const int gj0, const int bw, const int bh, const int cz,
                         __global const int4 *pos, __global const float4 *gauge, const int nsites,
                         __global int *labels)
{
    int i = get_global_id(0), j = get_global_id(1);
    if (i >= bw || j >= bh) return;
    int cx = label_coord(gi0 + i), cy = label_coord(gj0 + j);
    float best = INFINITY;
    int best_s = 0x7fffffff;
    for (int s = 0; s < nsites; ++s)
        consider(pos, gauge, s, cx, cy, cz, &best, &best_s);
    labels[j * bw + i] = best_s;
}

/* Per boundary edge between sites a = left[e] and b = right[e]: the facet pair generating the
 * bisector there (Proposition 1; code = fa * NF + fb) and the point where the bisector crosses the
 * segment joining the two label centers (cross[e], in label units from the block origin).  mid2:
 * edge midpoints in half-label units from the block origin; a vertical edge has an even x.
 *
 * Both are taken on the bisector itself, not at the edge's midpoint: a site's own facets can
 * change a few micrometres from the bisector (where two sites' heights differ by less than what a
 * side facet's distance gains over half a label, the base facet of one wins on its side of the
 * wall, its side facet on the other), and the facets at the midpoint are then those of the next
 * piece or of none: a bend's two pieces got the same code and the wall went straight across.
 *
 * Along the segment, t = 0 at the center at -1/2 and 1 at the other, d_s is convex piecewise
 * linear: the maximum of its facets' lines.  Each site keeps the lines of its facets at the two
 * ends, i0 (the largest at t = 0) and i1 (at t = 1).  Where i0 == i1 for both (cone_pieces, nine
 * edges in ten), f = d_a - d_b is linear and its zero exact.  Elsewhere (cone_bends, which
 * cone_pieces leaves code -1) i0's and i1's lines meet at the site's kink; f is linear between
 * the kinks, and the first of the intervals [0, tka, tkb, 1] (in order) where f changes sign holds
 * the zero, with one facet per site (exact but where a third facet of a site is the largest
 * strictly inside a label's segment: near the cone's axis).  Where f changes no sign (a tie at an
 * end), the end where |f| is smaller.  Two kernels: PoCL runs both sides of a branch for every
 * work-item, an early return for the edges it skips. */

/* The lines of d_s's two end facets along the segment c - o .. c + o: (value at t = 0, at t = 1)
 * of i0 in l0 and of i1 in l1; each value as site_dist() works it out (the same labels), the first
 * of equal maxima as facet. */
inline void end_lines(__global const int4 *pos, __global const float4 *gauge, int s, int cx, int cy, int cz,
                      int ox, int oy, int *i0, int *i1, float2 *l0, float2 *l1)
{
    int4 p = pos[s];
    float dz = (float)(cz - p.z);
    float dx0 = (float)(cx - ox - p.x), dy0 = (float)(cy - oy - p.y);
    float dx1 = (float)(cx + ox - p.x), dy1 = (float)(cy + oy - p.y);
    __global const float4 *g = gauge + s * NF;
    float a0 = -INFINITY, a1 = -INFINITY, b0 = -INFINITY, b1 = -INFINITY;
    int fa = 0, fb = 0;
    for (int f = 0; f < NF; ++f) {
        float4 q = g[f];
        float v0 = q.x * dx0 + q.y * dy0 + q.z * dz, v1 = q.x * dx1 + q.y * dy1 + q.z * dz;
        int ta = v0 > a0, tb = v1 > b1;
        a1 = ta ? v1 : a1;
        a0 = ta ? v0 : a0;
        fa = ta ? f : fa;
        b0 = tb ? v0 : b0;
        b1 = tb ? v1 : b1;
        fb = tb ? f : fb;
    }
    *i0 = fa;
    *i1 = fb;
    *l0 = (float2)(a0, a1);
    *l1 = (float2)(b0, b1);
}

/* A site's kink, where its lines l0 (the larger at t = 0) and l1 (at t = 1) meet: at t = u / d
 * (u, d = u + w >= 0; d = 0: none, the two lines are one, or i0 == i1).  And d times a line's value
 * there: the sign of f at the kink without a division. */
inline float2 kink_of(int i0, int i1, float2 l0, float2 l1)
{
    float u = l0.x - l1.x, d = u + (l1.y - l0.y);
    return i0 == i1 ? (float2)(0.0f, 0.0f) : (float2)(u, d);
}

inline float scaled_at(float2 l, float2 k) { return l.x * k.y + (l.y - l.x) * k.x; }

inline float f_at_kink(float2 la0, float2 la1, float2 lb0, float2 lb1, float2 k)
{
    return max_f(scaled_at(la0, k), scaled_at(la1, k)) - max_f(scaled_at(lb0, k), scaled_at(lb1, k));
}

__kernel void cone_pieces(const int gi0, const int gj0, const int cz, __global const int4 *pos,
                          __global const float4 *gauge, __global const int2 *mid2,
                          __global const int *left, __global const int *right, __global int *code,
                          __global float2 *cross, const int n)
{
    int e = get_global_id(0);
    if (e >= n) return;
    int2 m = mid2[e];
    int cx = gi0 * LABEL_UNITS + m.x * HALF_UNITS, cy = gj0 * LABEL_UNITS + m.y * HALF_UNITS;
    int vertical = (m.x & 1) == 0;
    int ox = vertical ? HALF_UNITS : 0, oy = vertical ? 0 : HALF_UNITS;
    int a0, a1, b0, b1;
    float2 la0, la1, lb0, lb1;
    end_lines(pos, gauge, left[e], cx, cy, cz, ox, oy, &a0, &a1, &la0, &la1);
    end_lines(pos, gauge, right[e], cx, cy, cz, ox, oy, &b0, &b1, &lb0, &lb1);
    float f0 = la0.x - lb0.x, f3 = la1.y - lb1.y;
    float t = f0 == f3 ? 0.5f : min_f(max_f(f0 / (f0 - f3), 0.0f), 1.0f);
    code[e] = a0 == a1 && b0 == b1 ? a0 * NF + b0 : -1;
    float2 at = (float2)(0.5f * (float)m.x, 0.5f * (float)m.y);
    if (vertical) at.x += t - 0.5f; else at.y += t - 0.5f;
    cross[e] = at;
}

__kernel void cone_bends(const int gi0, const int gj0, const int cz, __global const int4 *pos,
                         __global const float4 *gauge, __global const int2 *mid2,
                         __global const int *left, __global const int *right, __global int *code,
                         __global float2 *cross, const int n)
{
    int e = get_global_id(0);
    if (e >= n || code[e] >= 0) return;
    int2 m = mid2[e];
    int cx = gi0 * LABEL_UNITS + m.x * HALF_UNITS, cy = gj0 * LABEL_UNITS + m.y * HALF_UNITS;
    int vertical = (m.x & 1) == 0;
    int ox = vertical ? HALF_UNITS : 0, oy = vertical ? 0 : HALF_UNITS;
    int a0, a1, b0, b1;
    float2 la0, la1, lb0, lb1;
    end_lines(pos, gauge, left[e], cx, cy, cz, ox, oy, &a0, &a1, &la0, &la1);
    end_lines(pos, gauge, right[e], cx, cy, cz, ox, oy, &b0, &b1, &lb0, &lb1);
    /* One division: the signs of f at 0, at the kinks in order and at 1 tell how many kinks lie
     * before the zero, so each site's facet there, and the zero is that facet pair's. */
    float2 ka = kink_of(a0, a1, la0, la1), kb = kink_of(b0, b1, lb0, lb1);
    int has_a = ka.y > 0.0f, has_b = kb.y > 0.0f;
    int a_first = has_a && (!has_b || ka.x * kb.y <= kb.x * ka.y);     /* t_a <= t_b */
    float f0 = la0.x - lb0.x, f3 = la1.y - lb1.y;         /* the exact values at the ends */
    int s0 = f0 > 0.0f, s3 = f3 > 0.0f;
    int sa = has_a ? f_at_kink(la0, la1, lb0, lb1, ka) > 0.0f : s3;  /* a site without a kink: at 1 */
    int sb = has_b ? f_at_kink(la0, la1, lb0, lb1, kb) > 0.0f : s3;
    int s1 = a_first ? sa : sb, s2 = a_first ? sb : sa;
    /* Kinks passed before the first change of sign; none (a tie at an end): the end where |f| is
     * smaller, 0 or both. */
    int passed = s0 != s1 ? 0 : s1 != s2 ? 1 : s2 != s3 ? 2 : abs_f(f0) <= abs_f(f3) ? 0 : 2;
    int past_a = has_a && (passed == 2 || (passed == 1 && a_first));
    int past_b = has_b && (passed == 2 || (passed == 1 && !a_first));
    float2 la = past_a ? la1 : la0, lb = past_b ? lb1 : lb0;
    float g0 = la.x - lb.x, g1 = la.y - lb.y;
    float t = g0 == g1 ? 0.5f : min_f(max_f(g0 / (g0 - g1), 0.0f), 1.0f);
    code[e] = (past_a ? a1 : a0) * NF + (past_b ? b1 : b0);
    float2 at = (float2)(0.5f * (float)m.x, 0.5f * (float)m.y);
    if (vertical) at.x += t - 0.5f; else at.y += t - 0.5f;
    cross[e] = at;
}
