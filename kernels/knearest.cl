/* k-nearest graph of the orthotropic foam (seed 003 §4.1 eqs. (3)-(5), §4.2).
 *
 * One work item per query node i: the K sites j != i with the smallest
 * symmetric anisotropic distance
 *     d(i, j) = (sqrt(D^T M_i D) + sqrt(D^T M_j D)) / 2,   D = p_j - p_i,
 * ties broken by the global site key (the smaller key wins), so the answer
 * is a function of the sites only, never of the block they were loaded in.
 *
 * Coordinates are fixed-point integers (UNITS = 1024 per coarse cell,
 * relative to the window's first cell): D is exact, converted exactly to
 * double, and the quadratic forms are evaluated in a fixed order with
 * FP_CONTRACT off (no FMA), so the host's numpy brute force computes the
 * same bits.  sqrt in double is correctly rounded in OpenCL.
 *
 * Search, exact by construction:
 *   1. R0 = the K-th smallest d over the sites of the cells within NB cells
 *      of i's cell (at least K sites besides i: one site per coarse cell).
 *   2. Any j with d(i, j) <= R satisfies d_i(D) <= RHO = SCALE * R, where
 *      SCALE = 2 / (1 + s) and s <= d_j(D) / d_i(D) for all sites (the host
 *      passes s = 1 for a constant metric, else 1 / H_max).  So j lies in the
 *      ellipse D^T M_i D <= RHO^2, whose bounding box has half-widths
 *      RHO * sqrt((M_i^-1)_aa) (``wid``).  The cells of that box (for R0),
 *      clamped to the window, are scanned.
 *   3. The box for the final K-th distance R* must lie in the window, else
 *      the window was too small: flag[t] = 1 (the host treats it as a bug).
 *
 * Compile-time: DIM (2 or 3), K (neighbours), NB (cells each side in step 1).
 * metric: per site (m00, m01, m02, m11, m12, m22); wid: per site 3 doubles.
 */
#pragma OPENCL FP_CONTRACT OFF
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

#define UNITS 1024

inline double quad(__global const double *m, double dx, double dy, double dz)
{
#if DIM == 2
    return m[0] * dx * dx + m[3] * dy * dy + 2.0 * (m[1] * dx * dy);
#else
    return m[0] * dx * dx + m[3] * dy * dy + m[5] * dz * dz
        + 2.0 * (m[1] * dx * dy + m[2] * dx * dz + m[4] * dy * dz);
#endif
}

/* Insert (d, key, idx) into the sorted best-K list (d, then key, ascending). */
inline void keep_best(double *bd, long *bk, int *bi, double d, long kj, int j)
{
    if (d > bd[K - 1] || (d == bd[K - 1] && kj >= bk[K - 1]))
        return;
    int c = K - 1;
    while (c > 0 && (d < bd[c - 1] || (d == bd[c - 1] && kj < bk[c - 1]))) {
        bd[c] = bd[c - 1]; bk[c] = bk[c - 1]; bi[c] = bi[c - 1];
        --c;
    }
    bd[c] = d; bk[c] = kj; bi[c] = j;
}

inline void scan(int i, int4 p, __global const double *mi, long ki,
                 int x0, int x1, int y0, int y1, int z0, int z1, int nx, int ny,
                 __global const int4 *pos, __global const double *metric, __global const long *key,
                 __global const int *cell_start, double *bd, long *bk, int *bi)
{
    for (int c = 0; c < K; ++c) { bd[c] = INFINITY; bk[c] = LONG_MAX; bi[c] = -1; }
    for (int iz = z0; iz <= z1; ++iz)
        for (int iy = y0; iy <= y1; ++iy)
            for (int ix = x0; ix <= x1; ++ix) {
                int cell = (iz * ny + iy) * nx + ix;
                int e = cell_start[cell + 1];
                for (int j = cell_start[cell]; j < e; ++j) {
                    if (j == i)
                        continue;
                    int4 q = pos[j];
                    double dx = (double)(q.x - p.x), dy = (double)(q.y - p.y), dz = (double)(q.z - p.z);
                    double d = 0.5 * (sqrt(quad(mi, dx, dy, dz)) + sqrt(quad(metric + 6 * j, dx, dy, dz)));
                    keep_best(bd, bk, bi, d, key[j], j);
                }
            }
}

/* Cell range [lo, hi] along one axis of the box c +- hw (units), and whether it fits in 0..n-1. */
inline int2 cell_range(int c, double hw, int n, int *outside)
{
    int lo = (int)floor(((double)c - hw) / UNITS);
    int hi = (int)floor(((double)c + hw) / UNITS);
    if (lo < 0 || hi > n - 1)
        *outside = 1;
    return (int2)(max(lo, 0), min(hi, n - 1));
}

__kernel void knn(__global const int4 *pos, __global const double *metric, __global const double *wid,
                  __global const long *key, __global const int *cell_start,
                  int nx, int ny, int nz, double scale,
                  __global const int *query, int nq, __global int *nbr, __global int *flag)
{
    int t = get_global_id(0);
    if (t >= nq)
        return;
    int i = query[t];
    int4 p = pos[i];
    __global const double *mi = metric + 6 * i;
    __global const double *w = wid + 3 * i;
    long ki = key[i];
    double bd[K];
    long bk[K];
    int bi[K];

    /* 1. A first bound from the nearby cells. */
    int cx = p.x / UNITS, cy = p.y / UNITS, cz = p.z / UNITS;
    int bad = 0;
    scan(i, p, mi, ki, max(cx - NB, 0), min(cx + NB, nx - 1), max(cy - NB, 0), min(cy + NB, ny - 1),
#if DIM == 2
         0, 0,
#else
         max(cz - NB, 0), min(cz + NB, nz - 1),
#endif
         nx, ny, pos, metric, key, cell_start, bd, bk, bi);
    double r0 = bd[K - 1];
    if (!(r0 < INFINITY)) {
        flag[t] = 2;
        return;
    }

    /* 2. Every site that can beat R0: the bounding box of the metric ellipse. */
    double rho = scale * r0 * (1.0 + 1e-9);
    int ignore = 0;
    int2 rx = cell_range(p.x, rho * w[0] + 2.0, nx, &ignore);
    int2 ry = cell_range(p.y, rho * w[1] + 2.0, ny, &ignore);
#if DIM == 2
    int2 rz = (int2)(0, 0);
#else
    int2 rz = cell_range(p.z, rho * w[2] + 2.0, nz, &ignore);
#endif
    scan(i, p, mi, ki, rx.x, rx.y, ry.x, ry.y, rz.x, rz.y, nx, ny, pos, metric, key, cell_start, bd, bk, bi);

    /* 3. The final bound's box must lie in the window. */
    rho = scale * bd[K - 1] * (1.0 + 1e-9);
    cell_range(p.x, rho * w[0] + 2.0, nx, &bad);
    cell_range(p.y, rho * w[1] + 2.0, ny, &bad);
#if DIM == 3
    cell_range(p.z, rho * w[2] + 2.0, nz, &bad);
#endif
    flag[t] = bad;
    for (int c = 0; c < K; ++c)
        nbr[t * K + c] = bi[c];
}
