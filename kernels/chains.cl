/* Walks along graphs, one work-item per walk:
 *
 * - boundary_*: the boundaries of a labels grid, chained (the label foams'
 *   boundary extractor, slicer/boundaries.py);
 * - euler_trails: a planar graph of polylines chained into Euler trails
 *   (slicer/graph.py euler_trails), the whole graph in one work-item;
 * - path_neighbours, path_order: the print order of open paths (slicer/planner.py
 *   open_order), the tour in one work-item.
 *
 * In one file, so one program: a process builds each program it uses once,
 * and even from pyopencl's binary cache that costs tens of milliseconds. */
#pragma OPENCL FP_CONTRACT OFF

/* Boundary chains of a labels grid (slicer/boundaries.py; seed 002 §4.4).
 *
 * The grid is rows x cols labels, row-major.  Lattice vertex (r, c), 0 <= r <=
 * rows and 0 <= c <= cols, has id r * (cols + 1) + c.  Edges between squares
 * of different labels are numbered as the host reads them: first the
 * vertical ones (between (i, j) and (i, j + 1), on column line j + 1) in the
 * grid's order, then the horizontal ones (between (i, j) and (i + 1, j), on
 * row line i + 1).  Each points the way that keeps the smaller label on its
 * left: a vertical edge runs up (to row i + 1) where lab(i, j) < lab(i, j + 1),
 * a horizontal one east (to column j + 1) where lab(i + 1, j) < lab(i, j).
 *
 * Five passes: boundary_count (edges per row, for the host's offsets),
 * boundary_edges (the edges), boundary_links (the edge before and after each
 * one through a vertex where exactly one edge comes in and one goes out),
 * boundary_chains (per chain head, its chain's point count) and
 * boundary_points (per chain, its points). */

/* Per row r: its vertical edges (counts[r]), and the horizontal ones between it and row r + 1
 * (counts[rows + r]): one buffer, one read (each command costs PoCL's CPU device about 0.1 ms). */
__kernel void boundary_count(__global const int *lab, const int rows, const int cols, __global int *counts)
{
    int r = get_global_id(0);
    if (r >= rows) return;
    __global const int *row = lab + r * cols;
    int v = 0, h = 0;
    for (int j = 0; j + 1 < cols; ++j) v += row[j] != row[j + 1];
    if (r + 1 < rows)
        for (int j = 0; j < cols; ++j) h += row[j] != row[j + cols];
    counts[r] = v;
    counts[rows + r] = h;
}

/* Per row, its edges from offsets voff[r] and hoff[r]: tail and head vertices, the labels on the left
 * and the right, the midpoint (column, row) in half-lattice units, and each edge's id by its grid
 * position (eid_v, eid_h: index i * cols + j; only where an edge is). */
__kernel void boundary_edges(__global const int *lab, const int rows, const int cols,
                             __global const int *voff, __global const int *hoff,
                             __global int *tail, __global int *head, __global int *left, __global int *right,
                             __global int2 *mid2, __global int *eid_v, __global int *eid_h)
{
    int r = get_global_id(0);
    if (r >= rows) return;
    int w = cols + 1;
    __global const int *row = lab + r * cols;
    int e = voff[r];
    for (int j = 0; j + 1 < cols; ++j) {
        int a = row[j], b = row[j + 1];
        if (a == b) continue;
        int lo = r * w + j + 1, hi = lo + w;
        tail[e] = a < b ? lo : hi;
        head[e] = a < b ? hi : lo;
        left[e] = min(a, b);
        right[e] = max(a, b);
        mid2[e] = (int2)(2 * (j + 1), 2 * r + 1);
        eid_v[r * cols + j] = e++;
    }
    if (r + 1 >= rows) return;
    e = hoff[r];
    for (int j = 0; j < cols; ++j) {
        int bot = row[j], top = row[j + cols];
        if (bot == top) continue;
        int west = (r + 1) * w + j;
        tail[e] = top < bot ? west : west + 1;
        head[e] = top < bot ? west + 1 : west;
        left[e] = min(bot, top);
        right[e] = max(bot, top);
        mid2[e] = (int2)(2 * j + 1, 2 * (r + 1));
        eid_h[r * cols + j] = e++;
    }
}

/* The edges at vertex (vr, vc): the one coming in (-1 none, -2 more than one) and the one going out. */
inline int2 vertex_links(__global const int *lab, int rows, int cols, __global const int *eid_v,
                         __global const int *eid_h, int vr, int vc)
{
    int in_e = -1, out_e = -1;
    if (vc >= 1 && vc < cols) {                 /* vertical edges on column line vc, below and above */
        for (int i = vr - 1; i <= vr; ++i) {
            if (i < 0 || i >= rows) continue;
            int a = lab[i * cols + vc - 1], b = lab[i * cols + vc];
            if (a == b) continue;
            int id = eid_v[i * cols + vc - 1];
            int comes_in = (a < b) == (i == vr - 1);        /* runs up: into its upper vertex */
            if (comes_in) in_e = in_e == -1 ? id : -2; else out_e = out_e == -1 ? id : -2;
        }
    }
    if (vr >= 1 && vr < rows) {                 /* horizontal edges on row line vr, west and east */
        for (int j = vc - 1; j <= vc; ++j) {
            if (j < 0 || j >= cols) continue;
            int bot = lab[(vr - 1) * cols + j], top = lab[vr * cols + j];
            if (bot == top) continue;
            int id = eid_h[(vr - 1) * cols + j];
            int comes_in = (top < bot) == (j == vc - 1);    /* runs east: into its eastern vertex */
            if (comes_in) in_e = in_e == -1 ? id : -2; else out_e = out_e == -1 ? id : -2;
        }
    }
    return (int2)(in_e, out_e);
}

/* next[e]: the edge continuing e through its head vertex where exactly one edge comes in (e) and one
 * goes out, else -1; prev[] of that edge: e (prev[] is -1 beforehand: the host fills it).  Each
 * such vertex is looked at once, by the edge coming in. */
__kernel void boundary_links(__global const int *lab, const int rows, const int cols,
                             __global const int *eid_v, __global const int *eid_h,
                             __global const int *tail, __global const int2 *mid2,
                             const int n, __global int *prev, __global int *next)
{
    int e = get_global_id(0);
    if (e >= n) return;
    /* The edge's two vertices from its midpoint (no division: a vertex id's row and column would
     * take one each): (r, c) and the next one up (a vertical edge) or east (a horizontal one). */
    int2 m = mid2[e];
    int vertical = (m.x & 1) == 0;
    int r = m.y >> 1, c = m.x >> 1;
    int first_is_tail = tail[e] == r * (cols + 1) + c;
    int2 h = first_is_tail ? vertex_links(lab, rows, cols, eid_v, eid_h, r + vertical, c + !vertical)
                           : vertex_links(lab, rows, cols, eid_v, eid_h, r, c);
    int x = h.x >= 0 && h.y >= 0 ? h.y : -1;
    next[e] = x;
    if (x >= 0) prev[x] = e;
}

/* Whether the piece changes from edge e to edge x (use_piece 1: piece[]; else the edges' directions). */
inline int piece_changes(__global const int *piece, int use_piece, __global const int *tail,
                         __global const int *head, int e, int x)
{
    return use_piece ? piece[x] != piece[e] : head[x] - tail[x] != head[e] - tail[e];
}

/* One work-item per edge; an edge with no edge before it (prev[e] < 0) heads a chain, which runs
 * along next until -1.  info[e] becomes the chain's point count (below), and info[x] = 0 for the
 * chain's other edges; edges of closed loops (no head) keep the -1 they start with. */
__kernel void boundary_chains(__global const int *prev, __global const int *next, __global const int *tail,
                              __global const int *head, __global const int *piece, const int use_piece,
                              const int n, __global int *info)
{
    int h = get_global_id(0);
    if (h >= n || prev[h] >= 0) return;
    int m = 2;
    for (int e = h, x = next[h]; x >= 0; e = x, x = next[x]) {
        info[x] = 0;
        m += piece_changes(piece, use_piece, tail, head, e, x);
    }
    info[h] = m;
}

/* One work-item per chain head heads[k] (a closed loop's head: its smallest edge, where it is cut),
 * writing from at[k] on: the head's tail vertex, then, where a run of equal piece ends before the
 * chain does, the run's last edge's head vertex (use_cross 0) or cross[] there (use_cross 1), then
 * the last edge's head vertex.  A point is three ints: x and y (float bits, lattice units) and k. */
__kernel void boundary_points(__global const int *heads, const int nheads, __global const int *at,
                              __global const int *next, __global const int *tail, __global const int *head,
                              const int w, __global const int *piece, const int use_piece,
                              __global const float2 *cross, const int use_cross, __global int *out)
{
    int k = get_global_id(0);
    if (k >= nheads) return;
    int h = heads[k];
    __global int *o = out + 3 * at[k];
    o[0] = as_int((float)(tail[h] % w));
    o[1] = as_int((float)(tail[h] / w));
    o[2] = k;
    o += 3;
    int e = h;
    for (int x = next[h]; x >= 0 && x != h; e = x, x = next[x]) {
        if (piece_changes(piece, use_piece, tail, head, e, x)) {
            float2 p = use_cross ? cross[e] : (float2)((float)(head[e] % w), (float)(head[e] / w));
            o[0] = as_int(p.x);
            o[1] = as_int(p.y);
            o[2] = k;
            o += 3;
        }
    }
    o[0] = as_int((float)(head[e] % w));
    o[1] = as_int((float)(head[e] / w));
    o[2] = k;
}

/* Euler trails of a planar graph of polylines (slicer/graph.py euler_trails;
 * seed 003 §5.4: every beam printed once; seed 002 §5.4 and §7: fewer
 * restarts than "go to the next closest path").
 *
 * One work-item does the whole graph: the walk is sequential (Hierholzer),
 * and a layer's graph is a few thousand edges, so what matters is that it
 * runs as compiled code, not how parallel it is.
 *
 * Edges 0..P-1 are the real ones (ea[e] -> eb[e]; d0[e] and d1[e] the unit
 * directions leaving ea[e] and eb[e] along the polyline).  Odd vertices are
 * paired by virtual links appended after them (ea, eb have room for nv / 2
 * more): first along real edges, shortest first (by_len), so the travel
 * between two trails runs over a wall; the rest nearest first within their
 * component.  Then an Euler circuit per component, leaving each vertex by the
 * unused edge turning least from the way it came in (real edges before
 * virtual links; of equal turns, within TIE, the smaller edge id), is
 * rotated to begin after a virtual link and cut at the virtual links.
 *
 * Output: the real edges in trail order, out[2k], with out[2k + 1] bit 0 set
 * where the edge is walked from eb to ea, bit 1 where a trail begins (one
 * buffer: one read).
 * comp[v] is the smallest vertex of v's component; deg[v] its real degree.
 *
 * Two ways out whose turns differ by less than TIE (in cos) are a tie, which
 * the smaller edge id wins: mirror-image turns at a junction then go the same
 * way whatever the rounding of their directions. */
#define TIE 1e-6f

__kernel void euler_trails(const int P, const int nv,
                           __global int *ea, __global int *eb,
                           __global const float2 *d0, __global const float2 *d1,
                           __global const float2 *xy, __global const int *comp, __global const int *deg,
                           __global const int *by_len,
                           __global int *adj_start, __global int *adj, __global int *ptr,
                           __global uchar *flag, __global int *stack_v, __global int *stack_e,
                           __global int *circ_e, __global int *circ_v,
                           __global int *out)
{
    if (get_global_id(0) != 0) return;
    /* flag: per vertex, 1 where it is matched (the pairing); then per edge, 1 where it is used (the walk). */
    for (int v = 0; v < nv; ++v) flag[v] = 0;
    int ne = P;
    for (int k = 0; k < P; ++k) {
        int e = by_len[k], a = ea[e], b = eb[e];
        if (a != b && (deg[a] & 1) && (deg[b] & 1) && !flag[a] && !flag[b]) {
            flag[a] = 1;
            flag[b] = 1;
            ea[ne] = a;
            eb[ne] = b;
            ++ne;
        }
    }
    /* The odd vertices left over, in vertex order: each pairs with its nearest later one in the same
     * component (the first of equals).  A component has an even number of odd vertices, and the
     * pairs along real edges take two of the same component, so every one finds a partner. */
    int nl = 0;
    for (int v = 0; v < nv; ++v)
        if ((deg[v] & 1) && !flag[v]) stack_v[nl++] = v;
    for (int i = 0; i < nl; ++i) {
        int a = stack_v[i];
        if (flag[a]) continue;
        int best = -1;
        float best_d = INFINITY;
        for (int j = i + 1; j < nl; ++j) {
            int b = stack_v[j];
            if (flag[b] || comp[b] != comp[a]) continue;
            float2 d = xy[b] - xy[a];
            float dd = d.x * d.x + d.y * d.y;
            if (dd < best_d) { best_d = dd; best = b; }
        }
        if (best >= 0) {
            flag[a] = 1;
            flag[best] = 1;
            ea[ne] = a;
            eb[ne] = best;
            ++ne;
        }
    }
    /* Adjacency in edge order (a loop appears twice at its vertex). */
    for (int v = 0; v <= nv; ++v) adj_start[v] = 0;
    for (int e = 0; e < ne; ++e) { adj_start[ea[e] + 1]++; adj_start[eb[e] + 1]++; }
    for (int v = 0; v < nv; ++v) adj_start[v + 1] += adj_start[v];
    for (int v = 0; v < nv; ++v) ptr[v] = adj_start[v];
    for (int e = 0; e < ne; ++e) { adj[ptr[ea[e]]++] = e; adj[ptr[eb[e]]++] = e; }
    for (int v = 0; v < nv; ++v) ptr[v] = adj_start[v];
    for (int e = 0; e < ne; ++e) flag[e] = 0;
    int nout = 0;
    for (int start = 0; start < nv; ++start) {
        if (deg[start] == 0 || comp[start] != start) continue;     /* a component from its smallest vertex */
        int top = 0, m = 0;
        stack_v[0] = start;
        stack_e[0] = -1;
        while (top >= 0) {
            int v = stack_v[top], e_in = stack_e[top];
            int end = adj_start[v + 1];
            while (ptr[v] < end && flag[adj[ptr[v]]]) ptr[v]++;
            if (ptr[v] < end) {
                float2 din = (float2)(0.0f, 0.0f);
                if (e_in >= 0 && e_in < P)       /* minus the arriving direction: leaving v along e_in */
                    din = eb[e_in] == v ? d1[e_in] : d0[e_in];
                int best = -1, best_cls = 2;
                float best_dot = 0.0f;
                for (int k = ptr[v]; k < end; ++k) {
                    int e = adj[k];
                    if (flag[e]) continue;
                    int cls = e >= P;
                    float dot = 0.0f;
                    if (!cls) {
                        float2 dout = ea[e] == v ? d0[e] : d1[e];
                        dot = din.x * dout.x + din.y * dout.y;   /* -cos(turn): the straightest first */
                    }
                    if (cls < best_cls || (cls == best_cls && dot < best_dot - TIE)) {
                        best = e;
                        best_cls = cls;
                        best_dot = dot;
                    }
                }
                flag[best] = 1;
                ++top;
                stack_v[top] = ea[best] == v ? eb[best] : ea[best];
                stack_e[top] = best;
            } else {
                --top;
                if (e_in >= 0) { circ_e[m] = e_in; circ_v[m] = v; ++m; }
            }
        }
        /* The circuit is circ reversed: its j-th edge is circ_e[m-1-j], leaving vertex start (j = 0)
         * or circ_v[m-j].  Begin right after its first virtual link, if any. */
        int r = 0;
        for (int j = 0; j < m; ++j)
            if (circ_e[m - 1 - j] >= P) { r = j + 1; break; }
        int fresh = 1;
        for (int t = 0; t < m; ++t) {
            int j = (r + t) % m;
            int e = circ_e[m - 1 - j];
            if (e >= P) { fresh = 1; continue; }
            int from = j == 0 ? start : circ_v[m - j];
            out[2 * nout] = e;
            out[2 * nout + 1] = (ea[e] == from ? 0 : 1) | (fresh ? 2 : 0);
            fresh = 0;
            ++nout;
        }
    }
}

/* The print order of open paths (slicer/planner.py open_order; seed 002 §5.4 and §7: better than
 * "go to the next closest path").
 *
 * Endpoint 2i is path i's start, 2i + 1 its end, in integer micrometres (the G-code's resolution)
 * from a corner of the layer: squared distances are exact 64-bit integers, the same on every
 * device; only 2-opt's lengths (their square roots) are rounded. */
#define MAX_NEIGHBOURS 16

inline long sq_dist(int2 a, int2 b)
{
    long dx = (long)a.x - (long)b.x, dy = (long)a.y - (long)b.y;
    return dx * dx + dy * dy;
}

inline float dist_um(int2 a, int2 b) { return sqrt((float)sq_dist(a, b)); }

/* Per endpoint i, its k nearest other endpoints within reach (squared distance <= reach2), nearest
 * first, ties to the smaller index, -1 past the last.  The endpoints are binned on a grid of cells
 * at least reach wide (cell[i], row-major keys cy * ncx + cx sorted in keys, by_key the endpoints
 * in that order), so those in reach lie in the 3 x 3 cells around i's: three runs of keys. */
__kernel void path_neighbours(const int n, const int k, __global const int2 *pts, __global const int2 *cell,
                              __global const long *keys, __global const int *by_key, const int ncx,
                              const int ncy, const long reach2, __global int *knn)
{
    int i = get_global_id(0);
    if (i >= n) return;
    int2 p = pts[i], c = cell[i];
    long bd[MAX_NEIGHBOURS];
    int bj[MAX_NEIGHBOURS];
    int m = 0;
    for (int row = max(c.y - 1, 0); row <= min(c.y + 1, ncy - 1); ++row) {
        long k0 = (long)row * ncx + max(c.x - 1, 0), k1 = (long)row * ncx + min(c.x + 1, ncx - 1);
        int lo = 0, hi = n;
        while (lo < hi) {                       /* the first key >= k0 */
            int mid = (lo + hi) >> 1;
            if (keys[mid] < k0) lo = mid + 1; else hi = mid;
        }
        for (int s = lo; s < n && keys[s] <= k1; ++s) {
            int j = by_key[s];
            long d = sq_dist(p, pts[j]);
            if (j == i || d > reach2 || (m == k && (d > bd[k - 1] || (d == bd[k - 1] && j > bj[k - 1]))))
                continue;
            int t = m < k ? m++ : k - 1;
            while (t > 0 && (bd[t - 1] > d || (bd[t - 1] == d && bj[t - 1] > j))) {
                bd[t] = bd[t - 1];
                bj[t] = bj[t - 1];
                --t;
            }
            bd[t] = d;
            bj[t] = j;
        }
    }
    for (int t = 0; t < k; ++t) knn[i * k + t] = t < m ? bj[t] : -1;
}

/* The travel of a tour: from pos into each path's entry, out of its exit. */
inline float tour_travel(int n, __global const int2 *pts, int2 pos, __global const int *order,
                         __global const int *flip)
{
    float t = 0.0f;
    int2 at = pos;
    for (int i = 0; i < n; ++i) {
        int entry = 2 * order[i] + flip[i];
        t += dist_um(at, pts[entry]);
        at = pts[entry ^ 1];
    }
    return t;
}

/* One work-item: the n paths' order (out[0..n)) and flips (out[n..2n), 1: reversed) from pos.
 *
 * Nearest neighbour: after a path, the next is its exit's nearest neighbour (knn) whose path is
 * left, or, where none is, the nearest endpoint of any path left (the first of equals); the given
 * order (0, 1, ...; a foam's trails come in their Euler circuit's order) instead where its travel
 * is shorter.  Then 2-opt, at most `passes` passes: for the travel into position i, from point A
 * (the exit of position i - 1, or pos), the runs i..j whose last path's exit is one of A's
 * neighbours, reversed where that shortens the travel by more than a micrometre (reversing a run
 * of paths reverses each of them).  k = 0: nearest neighbour alone, over every endpoint.
 * alive (n) and exit_at (2n) are scratch. */
__kernel void path_order(const int n, const int k, __global const int2 *pts, __global const int *knn,
                         const int2 pos, const int passes, __global int *alive, __global int *exit_at,
                         __global int *out)
{
    if (get_global_id(0) != 0) return;
    __global int *order = out, *flip = out + n;
    for (int i = 0; i < n; ++i) alive[i] = 1;
    int2 at = pos;
    int ex = -1;
    for (int i = 0; i < n; ++i) {
        int j = -1;
        if (ex >= 0)
            for (int t = 0; t < k; ++t) {
                int q = knn[ex * k + t];
                if (q < 0) break;
                if (alive[q >> 1]) { j = q; break; }
            }
        if (j < 0) {
            long best = LONG_MAX;
            for (int q = 0; q < 2 * n; ++q) {
                if (!alive[q >> 1]) continue;
                long d = sq_dist(at, pts[q]);
                if (d < best) { best = d; j = q; }
            }
        }
        order[i] = j >> 1;
        flip[i] = j & 1;
        alive[j >> 1] = 0;
        ex = j ^ 1;
        at = pts[ex];
    }
    if (k == 0) return;                                 /* plain nearest neighbour */
    /* The given order where it travels less (alive, all 0 now, holds it: no flips). */
    for (int i = 0; i < n; ++i) exit_at[i] = i;
    if (tour_travel(n, pts, pos, exit_at, alive) < tour_travel(n, pts, pos, order, flip))
        for (int i = 0; i < n; ++i) { order[i] = i; flip[i] = 0; }
    if (n < 3) return;
    for (int q = 0; q < 2 * n; ++q) exit_at[q] = -1;     /* per endpoint: the position of the path it is the exit of */
    for (int i = 0; i < n; ++i) exit_at[(2 * order[i] + flip[i]) ^ 1] = i;
    for (int pass = 0; pass < passes; ++pass) {
        int improved = 0;
        for (int i = 0; i + 1 < n; ++i) {
            int a = i > 0 ? (2 * order[i - 1] + flip[i - 1]) ^ 1 : -1;
            int2 pa = a >= 0 ? pts[a] : pos, ps = pts[2 * order[i] + flip[i]];
            float d_as = dist_um(pa, ps), best = 1.0f;
            int best_j = -1;
            for (int t = 0; a >= 0 && t < k; ++t) {
                int q = knn[a * k + t];
                if (q < 0) break;
                int j = exit_at[q];
                if (j <= i) continue;                   /* q must be the exit of a path after i */
                int2 pe = pts[q];
                float gain = d_as - dist_um(pa, pe);
                if (j + 1 < n) {
                    int2 pn = pts[2 * order[j + 1] + flip[j + 1]];
                    gain += dist_um(pe, pn) - dist_um(ps, pn);
                }
                if (gain > best) { best = gain; best_j = j; }
            }
            if (best_j < 0) continue;
            for (int lo = i, hi = best_j; lo < hi; ++lo, --hi) {
                int o = order[lo], f = flip[lo];
                order[lo] = order[hi];
                flip[lo] = flip[hi];
                order[hi] = o;
                flip[hi] = f;
            }
            for (int m = i; m <= best_j; ++m) {
                flip[m] ^= 1;
                int e = (2 * order[m] + flip[m]) ^ 1;
                exit_at[e] = m;
                exit_at[e ^ 1] = -1;
            }
            improved = 1;
        }
        if (!improved) break;
    }
}
