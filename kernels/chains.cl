/* Walking boundary chains (shared by the label foams' boundary extractor).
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
