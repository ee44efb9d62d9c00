/* Walks along graphs, one work-item per walk:
 *
 * - chain_walk: boundary chains (shared by the label foams' boundary
 *   extractor, slicer/boundaries.py);
 * - euler_trails: a planar graph of polylines chained into Euler trails
 *   (slicer/graph.py euler_trails), the whole graph in one work-item.
 *
 * In one file, so one program: a process builds each program it uses once,
 * and even from pyopencl's binary cache that costs tens of milliseconds. */
#pragma OPENCL FP_CONTRACT OFF

/* Boundary chains.
 *
 * next[e] is the edge that continues edge e through a vertex where exactly two
 * edges meet, or -1.  One work-item per chain head (an edge that continues no
 * other) walks its chain and writes, for every edge, the chain's head and the
 * edge's position in it.  Closed loops have no head: their edges are left at -1. */
__kernel void chain_walk(__global const int *next, __global const int *heads, const int nheads,
                         __global int *first, __global int *rank)
{
    int t = get_global_id(0);
    if (t >= nheads) return;
    int h = heads[t];
    int r = 0;
    for (int e = h; e >= 0; e = next[e]) {
        first[e] = h;
        rank[e] = r++;
    }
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
 * Output: the real edges in trail order, out_e[k], with out_f[k] bit 0 set
 * where the edge is walked from eb to ea, bit 1 where a trail begins.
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
                           __global int *out_e, __global int *out_f)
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
            out_e[nout] = e;
            out_f[nout] = (ea[e] == from ? 0 : 1) | (fresh ? 2 : 0);
            fresh = 0;
            ++nout;
        }
    }
}
