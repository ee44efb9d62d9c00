/* Walks along graphs, one work-item per walk:
 *
 * - boundary_*: the boundaries of a labels grid, chained (the label foams'
 *   boundary extractor, slicer/boundaries.py);
 * - euler_trails: a planar graph of polylines chained into Euler trails
 *   (slicer/graph.py euler_trails), the whole graph in one work-item.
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

/* prev[e] / next[e]: the edge continuing e backwards / forwards through a vertex with exactly one edge
 * in and one out, or -1. */
__kernel void boundary_links(__global const int *lab, const int rows, const int cols,
                             __global const int *eid_v, __global const int *eid_h,
                             __global const int *tail, __global const int *head, const int n,
                             __global int *prev, __global int *next)
{
    int e = get_global_id(0);
    if (e >= n) return;
    int w = cols + 1;
    int2 t = vertex_links(lab, rows, cols, eid_v, eid_h, tail[e] / w, tail[e] % w);
    int2 h = vertex_links(lab, rows, cols, eid_v, eid_h, head[e] / w, head[e] % w);
    prev[e] = t.x >= 0 && t.y >= 0 ? t.x : -1;
    next[e] = h.x >= 0 && h.y >= 0 ? h.y : -1;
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
