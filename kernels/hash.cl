/* Integer hash and jitter shared by all foams (mirrors slicer/sites.py).
 * Only 32-bit unsigned arithmetic: numpy and OpenCL C give the same bits. */
#ifndef FS_HASH_CL
#define FS_HASH_CL

inline uint fs_mix(uint h, int w)
{
    h ^= ((uint)w) * 0x9E3779B1u;
    h = rotate(h, 13u);
    return h * 5u + 0xE6546B64u;
}

inline uint fs_final(uint h)
{
    h ^= h >> 16;
    h *= 0x85EBCA77u;
    h ^= h >> 13;
    h *= 0xC2B2AE3Du;
    h ^= h >> 16;
    return h;
}

/* Hash of (ix, iy, iz, level, seed, axis), as sites.jitter computes it. */
inline uint fs_cell_hash(int ix, int iy, int iz, int level, int seed, int axis)
{
    uint h = 0x2545F491u;
    h = fs_mix(h, ix); h = fs_mix(h, iy); h = fs_mix(h, iz);
    h = fs_mix(h, level); h = fs_mix(h, seed); h = fs_mix(h, axis);
    return fs_final(h);
}

/* 24-bit fraction in [0, 1): exact in float32. */
inline float fs_unit(uint h) { return (float)(h >> 8) * (1.0f / 16777216.0f); }

/* Jitter of leaf cells: cells (ix, iy, iz, level) -> jitter fractions (x, y, z, 0). */
__kernel void fs_jitter(__global const int4 *cells, const int seed, __global float4 *out, const int n)
{
    int i = get_global_id(0);
    if (i >= n) return;
    int4 c = cells[i];
    out[i] = (float4)(fs_unit(fs_cell_hash(c.x, c.y, c.z, c.w, seed, 0)),
                      fs_unit(fs_cell_hash(c.x, c.y, c.z, c.w, seed, 1)),
                      fs_unit(fs_cell_hash(c.x, c.y, c.z, c.w, seed, 2)), 0.0f);
}
#endif
