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
 * Compile-time: NF (facets per site), TILE (labels per tile side), SUPER
 * (tiles per super tile side), MAXC / MAXS (candidates kept per tile / super tile).
 */
#pragma OPENCL FP_CONTRACT OFF

#define LABEL_UNITS 1024
#define HALF_UNITS 512

inline float site_dist(__global const float4 *g, float dx, float dy, float dz)
{
    float m = -INFINITY;
    for (int f = 0; f < NF; ++f) {
        float4 q = g[f];
        m = fmax(m, q.x * dx + q.y * dy + q.z * dz);
    }
    return m;
}

inline int label_coord(int gi) { return gi * LABEL_UNITS + HALF_UNITS; }

/* Bounds of d over the tile's label centers: lo = max_f min_corners, hi = max over corners. */
inline float2 site_bounds(__global const float4 *g, int4 s, int cx0, int cx1, int cy0, int cy1, int cz)
{
    float dx0 = (float)(cx0 - s.x), dx1 = (float)(cx1 - s.x);
    float dy0 = (float)(cy0 - s.y), dy1 = (float)(cy1 - s.y);
    float dz = (float)(cz - s.z);
    float lo = -INFINITY, hi = -INFINITY;
    for (int f = 0; f < NF; ++f) {
        float4 q = g[f];
        float a = q.x * dx0 + q.y * dy0 + q.z * dz;
        float b = q.x * dx1 + q.y * dy0 + q.z * dz;
        float c = q.x * dx0 + q.y * dy1 + q.z * dz;
        float d = q.x * dx1 + q.y * dy1 + q.z * dz;
        lo = fmax(lo, fmin(fmin(a, b), fmin(c, d)));
        hi = fmax(hi, fmax(fmax(a, b), fmax(c, d)));
    }
    return (float2)(lo, hi);
}

/* Candidate lists, in two levels.  A tile's list holds every site whose lower
 * bound over the tile's label centers is <= the smallest upper bound of any
 * site (supplemental §3.2-3.3, made per tile): no other site can be nearest
 * for a label of the tile.  Super tiles (SUPER x SUPER tiles) scan the
 * coarse cells of their search window; tiles filter their super tile's list.
 * A list that overflows is marked -1 and its users scan the window instead.
 * range: per (super) tile (ix0, ix1, iy0, iy1), local coarse-cell bounds. */

#define FOR_WINDOW_SITES(r, body) \
    for (int iz = iz0; iz <= iz1; ++iz) \
        for (int iy = (r).z; iy <= (r).w; ++iy) \
            for (int ix = (r).x; ix <= (r).y; ++ix) { \
                int c_ = (iz * ncy + iy) * ncx + ix; \
                for (int s = cell_start[c_]; s < cell_start[c_ + 1]; ++s) { body } \
            }

inline float slack(float v) { return 1e-4f * (1.0f + fabs(v)); }

__kernel void cone_super(const int gi0, const int gj0, const int bw, const int bh, const int stiles_x,
                         const int nst, const int cz,
                         __global const int4 *pos, __global const float4 *gauge,
                         __global const int *cell_start, const int ncx, const int ncy,
                         const int iz0, const int iz1, __global const int4 *srange,
                         __global int *scand, __global int *scand_n)
{
    int t = get_global_id(0);
    if (t >= nst) return;
    int ext = SUPER * TILE;
    int i0 = (t % stiles_x) * ext, j0 = (t / stiles_x) * ext;
    int i1 = min(i0 + ext, bw) - 1, j1 = min(j0 + ext, bh) - 1;
    int cx0 = label_coord(gi0 + i0), cx1 = label_coord(gi0 + i1);
    int cy0 = label_coord(gj0 + j0), cy1 = label_coord(gj0 + j1);
    int4 r = srange[t];
    float best_hi = INFINITY;
    FOR_WINDOW_SITES(r, best_hi = fmin(best_hi, site_bounds(gauge + s * NF, pos[s], cx0, cx1, cy0, cy1, cz).y);)
    float limit = best_hi + slack(best_hi);
    int n = 0;
    __global int *out = scand + t * MAXS;
    FOR_WINDOW_SITES(r,
        float lo = site_bounds(gauge + s * NF, pos[s], cx0, cx1, cy0, cy1, cz).x;
        if (lo - slack(lo) <= limit) { if (n < MAXS) out[n] = s; ++n; })
    scand_n[t] = n <= MAXS ? n : -1;
}

__kernel void cone_candidates(const int gi0, const int gj0, const int bw, const int bh, const int tiles_x,
                              const int ntiles, const int cz,
                              __global const int4 *pos, __global const float4 *gauge,
                              __global const int *cell_start, const int ncx, const int ncy,
                              const int iz0, const int iz1, __global const int4 *range,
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
    if (sn < 0) { cand_n[t] = -1; return; }     /* the super tile overflowed: labels scan the window */
    __global const int *slist = scand + st * MAXS;
    float lo_of[MAXS];
    float best_hi = INFINITY;
    for (int k = 0; k < sn; ++k) {
        int s = slist[k];
        float2 b = site_bounds(gauge + s * NF, pos[s], cx0, cx1, cy0, cy1, cz);
        lo_of[k] = b.x;
        best_hi = fmin(best_hi, b.y);
    }
    float limit = best_hi + slack(best_hi);
    /* Keep the survivors sorted by lower bound (insertion), so labels can stop early. */
    int n = 0;
    __global int *out = cand + t * MAXC;
    __global float *out_lo = cand_lo + t * MAXC;
    for (int k = 0; k < sn; ++k) {
        float lo = lo_of[k] - slack(lo_of[k]);
        if (lo > limit) continue;
        if (n == MAXC) { n = MAXC + 1; break; }
        int m = n++;
        while (m > 0 && out_lo[m - 1] > lo) { out_lo[m] = out_lo[m - 1]; out[m] = out[m - 1]; --m; }
        out_lo[m] = lo;
        out[m] = slist[k];
    }
    cand_n[t] = n <= MAXC ? n : -1;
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

__kernel void cone_labels(const int gi0, const int gj0, const int bw, const int bh, const int tiles_x,
                          const int cz, __global const int4 *pos, __global const float4 *gauge,
                          __global const int *cell_start, const int ncx, const int ncy,
                          const int iz0, const int iz1, __global const int4 *range,
                          __global const int *cand, __global const float *cand_lo, __global const int *cand_n,
                          __global int *labels)
{
    int i = get_global_id(0), j = get_global_id(1);
    if (i >= bw || j >= bh) return;
    int t = (j / TILE) * tiles_x + i / TILE;
    int cx = label_coord(gi0 + i), cy = label_coord(gj0 + j);
    float best = INFINITY;
    int best_s = 0x7fffffff;
    int n = cand_n[t];
    if (n >= 0) {
        __global const int *list = cand + t * MAXC;
        __global const float *lo = cand_lo + t * MAXC;
        /* Sorted by a lower bound of d over the tile (already less its slack):
         * once it exceeds the best distance, no later site can win or tie. */
        for (int k = 0; k < n && lo[k] <= best; ++k)
            consider(pos, gauge, list[k], cx, cy, cz, &best, &best_s);
    } else {                      /* candidate list overflowed: scan the tile's whole range */
        int4 r = range[t];
        for (int iz = iz0; iz <= iz1; ++iz)
            for (int iy = r.z; iy <= r.w; ++iy)
                for (int ix = r.x; ix <= r.y; ++ix) {
                    int c = (iz * ncy + iy) * ncx + ix;
                    for (int s = cell_start[c]; s < cell_start[c + 1]; ++s)
                        consider(pos, gauge, s, cx, cy, cz, &best, &best_s);
                }
    }
    labels[j * bw + i] = best_s;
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

/* Facet pair generating the bisector at each boundary edge (Proposition 1):
 * for edge e between sites a = left[e] and b = right[e], at its midpoint
 * (given in half-label units from the block origin), the facet of each site's
 * cone that attains its distance.  code = fa * NF + fb. */
__kernel void cone_pieces(const int gi0, const int gj0, const int cz, __global const int4 *pos,
                          __global const float4 *gauge, __global const int2 *mid2,
                          __global const int *left, __global const int *right,
                          __global int *code, const int n)
{
    int e = get_global_id(0);
    if (e >= n) return;
    int2 m = mid2[e];
    int cx = gi0 * LABEL_UNITS + m.x * HALF_UNITS, cy = gj0 * LABEL_UNITS + m.y * HALF_UNITS;
    int f2[2];
    int sites2[2] = {left[e], right[e]};
    for (int w = 0; w < 2; ++w) {
        int s = sites2[w];
        int4 p = pos[s];
        float dx = (float)(cx - p.x), dy = (float)(cy - p.y), dz = (float)(cz - p.z);
        __global const float4 *g = gauge + s * NF;
        float best = -INFINITY;
        int arg = 0;
        for (int f = 0; f < NF; ++f) {
            float v = g[f].x * dx + g[f].y * dy + g[f].z * dz;
            if (v > best) { best = v; arg = f; }
        }
        f2[w] = arg;
    }
    code[e] = f2[0] * NF + f2[1];
}
