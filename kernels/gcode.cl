/* G-code move lines, as slicer/gcode.py's Writer.extrude_chain writes them with Python's
 * %-formats ("G1 X%.3f Y%.3f E%.5f\n" and the like), from numbers the host has already rounded.
 *
 * Per line: kind 0-3 (G0 X Y; G1 X Y E; G2/G3 X Y I J E), five numbers X, Y, I, J, E (the kind's
 * own are written), each as (k << 1) | sign with k = |value| x 1000 (E: x 100000) rounded to an
 * integer by the host, where that rounding is the decimal one (the host takes back any number
 * within rounding of a tie), and sign its sign bit ("-0.000" as %.3f writes a negative number
 * that rounds to zero); then a suffix (a feedrate, " F1800", or none) from a table of 16-byte
 * strings, and the newline.  Integer arithmetic only: no device needs doubles for it.
 */

#define STRIDE 128          /* bytes a line may take (the host keeps numbers under 1e6 mm) */
#define SUFFIX 16

__constant uchar LETTER[5] = {'X', 'Y', 'I', 'J', 'E'};
__constant uchar COLUMNS[4] = {0x03, 0x13, 0x1f, 0x1f};     /* the numbers of each kind, bit c: number c */

/* A number (k << 1 | sign) with dec decimals at p; returns the end. */
inline __global uchar *put_number(__global uchar *p, long num, int dec)
{
    ulong k = (ulong)num >> 1;
    ulong scale = dec == 3 ? 1000UL : 100000UL;
    ulong w = k / scale, f = k - w * scale;
    if (num & 1) *p++ = '-';
    uchar digits[20];
    int n = 0;
    do { digits[n++] = (uchar)('0' + w % 10UL); w /= 10UL; } while (w);
    while (n) *p++ = digits[--n];
    *p++ = '.';
    for (int j = dec - 1; j >= 0; --j) { p[j] = (uchar)('0' + f % 10UL); f /= 10UL; }
    return p + dec;
}

/* Line i at slot + i * STRIDE, its length in len[i]. */
__kernel void move_lines(const int n, __global const long *num, __global const uchar *kind,
                         __global const uchar *sfx, __global const uchar *suffixes,
                         __global uchar *slot, __global int *len)
{
    int i = get_global_id(0);
    if (i >= n) return;
    __global uchar *line = slot + (size_t)i * STRIDE;
    __global uchar *p = line;
    int k = kind[i];
    *p++ = 'G';
    *p++ = (uchar)('0' + k);
    for (int c = 0; c < 5; ++c) {
        if (!((COLUMNS[k] >> c) & 1)) continue;
        *p++ = ' ';
        *p++ = LETTER[c];
        p = put_number(p, num[i * 5 + c], c == 4 ? 5 : 3);
    }
    __global const uchar *s = suffixes + sfx[i] * SUFFIX;
    for (int j = 0; j < SUFFIX && s[j]; ++j) *p++ = s[j];
    *p++ = '\n';
    len[i] = (int)(p - line);
}

/* The lines one after another from out + 4 on, their total length in out[0..3] (little-endian):
 * one work-item (a layer's lines are a few thousand, 20 us). */
__kernel void pack_lines(const int n, __global const uchar *slot, __global const int *len, __global uchar *out)
{
    if (get_global_id(0) != 0) return;
    int at = 4;
    for (int i = 0; i < n; ++i) {
        __global const uchar *o = slot + (size_t)i * STRIDE;
        for (int j = 0; j < len[i]; ++j) out[at + j] = o[j];
        at += len[i];
    }
    int total = at - 4;
    out[0] = (uchar)(total & 255);
    out[1] = (uchar)((total >> 8) & 255);
    out[2] = (uchar)((total >> 16) & 255);
    out[3] = (uchar)((total >> 24) & 255);
}
