/* focalsweep: the 2D path of the PSF engine. Owned by src/focalsweep/psf/propagate.py (the engine that
 * walks the nodes is psf/engine.py).
 *
 * 1. pupil_average: the area-averaged complex pupil field of one wavelength, from sub-sample
 *    phases that the host reduced mod 2 pi in float64 (lens + spherical phases), inside the
 *    circular aperture: t[j, i] = mean over the S x S sub-samples of exp(i phase).
 * 2. cgemm: C = A B for complex matrices, tiled through local memory (the matrix DFT onto the
 *    sensor window: T = t Bx, then F = By T).
 * 3. chirp_factors / accumulate_scaled: the shared-propagation path (one field per wavelength and
 *    psi = 1/u + 1/d node): DFT factors at d_ref times a residual chirp, and the pixel integral
 *    of the intensity (a Gauss-Legendre rule per pixel; the field is computed at its nodes, read
 *    magnified by d_ref / d, bilinear between nodes) into every channel at once (a weights buffer).
 * 4. chirp_pad: the same node through a zero-padded FFT instead (large windows), read back by
 *    accumulate_scaled with WRAP = 1 and the FFT's pitch.
 */
#include "common.h"

#ifndef TILE
#define TILE 16
#endif

/* phase: (N*S, N*S) row-major, the sub-sample phases in [0, 2 pi); t: (N, N).
 * Sub-sample (r, c) sits at x = (c + 0.5) * ds - half, y = (r + 0.5) * ds - half. */
__kernel void pupil_average(__global const real_t *phase, __global cplx_t *t, const int N, const int S,
                            const real_t ds, const real_t half_width, const real_t R2) {
    const int i = get_global_id(0), j = get_global_id(1);
    const int NS = N * S;
    /* one float2 accumulator, not two scalars joined at the end: Oclgrind's uninitialized-value
     * check reports every store of a vector literal built from scalars (a false positive) */
    cplx_t acc = (cplx_t)(0, 0);
    for (int a = 0; a < S; ++a) {
        const int r = j * S + a;
        const real_t y = (r + (real_t)0.5) * ds - half_width;
        for (int b = 0; b < S; ++b) {
            const int c = i * S + b;
            const real_t x = (c + (real_t)0.5) * ds - half_width;
            if (x * x + y * y <= R2) {
                const real_t ph = (real_t)phase[(size_t)r * NS + c];
                real_t cs, sn;
                FS_SINCOS_OF(ph, sn, cs);
                acc += (cplx_t)(cs, sn);
            }
        }
    }
    t[(size_t)j * N + i] = acc * ((real_t)1 / (real_t)(S * S));
}

/* C (M x N) = A (M x K) B (K x N), complex, row-major. Global size rounded up to TILE. */
__kernel void cgemm(__global const cplx_t *A, __global const cplx_t *B, __global cplx_t *C,
                    const int M, const int N, const int K) {
    __local cplx_t As[TILE][TILE];
    __local cplx_t Bs[TILE][TILE];
    const int col = get_global_id(0), row = get_global_id(1);
    const int lc = get_local_id(0), lr = get_local_id(1);
    cplx_t acc = (cplx_t)(0, 0);
    for (int k0 = 0; k0 < K; k0 += TILE) {
        const int ka = k0 + lc, kb = k0 + lr;
        As[lr][lc] = (row < M && ka < K) ? A[(size_t)row * K + ka] : (cplx_t)(0, 0);
        Bs[lr][lc] = (kb < K && col < N) ? B[(size_t)kb * N + col] : (cplx_t)(0, 0);
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int k = 0; k < TILE; ++k) acc += c_mul(As[lr][k], Bs[k][lc]);
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (row < M && col < N) C[(size_t)row * N + col] = acc;
}

/* Bx[k, x] = c[k] D[k, x] and ByT[x, k] = the same (the window is square and centred, so the y
 * factor is the x factor transposed). D: (N, MF), c: (N,). Global size (MF, N). */
__kernel void chirp_factors(__global const cplx_t *D, __global const cplx_t *c, __global cplx_t *Bx,
                            __global cplx_t *ByT, const int N, const int MF) {
    const int x = get_global_id(0), k = get_global_id(1);
    const cplx_t v = c_mul(c[k], D[(size_t)k * MF + x]);
    Bx[(size_t)k * MF + x] = v;
    ByT[(size_t)x * N + k] = v;
}

#ifndef WRAP
#define WRAP 0
#endif

/* Where a read at u (pixels from the window centre, already magnified) falls on F's axis: the
 * index of the sample below it (the one above is the next) and the fraction t between them.
 * WRAP = 0: F is the matrix DFT's grid: the OS nodes of every pixel of the window padded by PAD
 *           pixels on each side, at (pixel + node / 2), in order.
 * WRAP = 1: F is a whole FFT: uniform, x = 0 at index 0, u in FFT samples (periodic). */
inline int locate(const real_t u, const int M, const int OS, const int PAD, __global const real_t *node, real_t *t) {
#if WRAP
    const real_t f = floor(u);
    *t = u - f;
    return (int)f;
#else
    const real_t fJ = floor(u + (real_t)0.5);
    const real_t v = 2 * (u - fJ); /* in [-1, 1) within pixel J */
    const int J = (int)fJ + M / 2 + PAD;
    int k = 0;
    while (k < OS && node[k] <= v) ++k;
    real_t lo, hi;
    int n;
    if (k == 0) {
        n = J * OS - 1; lo = node[OS - 1] - 2; hi = node[0];
    } else if (k == OS) {
        n = J * OS + OS - 1; lo = node[OS - 1]; hi = node[0] + 2;
    } else {
        n = J * OS + k - 1; lo = node[k - 1]; hi = node[k];
    }
    *t = (v - lo) / (hi - lo);
    return n;
#endif
}

/* |F|^2 at (r, c): zero outside the window grid; periodic for the FFT. */
inline real_t abs2_at(__global const cplx_t *F, const int MF, int r, int c) {
#if WRAP
    r = ((r % MF) + MF) % MF;
    c = ((c % MF) + MF) % MF;
    return c_abs2(F[(size_t)r * MF + c]);
#else
    return (r >= 0 && r < MF && c >= 0 && c < MF) ? c_abs2(F[(size_t)r * MF + c]) : (real_t)0;
#endif
}

/* The FFT path: P (NF x NF) = the pupil t (N x N) times the separable residual chirp c[i] c[j],
 * zero-padded. Global size (NF, NF). */
__kernel void chirp_pad(__global const cplx_t *t, __global const cplx_t *c, __global cplx_t *P, const int N,
                        const int NF) {
    const int i = get_global_id(0), j = get_global_id(1);
    cplx_t v = (cplx_t)(0, 0);
    if (i < N && j < N) v = c_mul(t[(size_t)j * N + i], c_mul(c[i], c[j]));
    P[(size_t)j * NF + i] = v;
}

/* The pixel integral of |F|^2 by a Gauss-Legendre rule: node holds the OS nodes g of a pixel in
 * [-1, 1], then their weights scaled to sum OS (omega). Pixel (i, j) of the window at sensor
 * distance d sums omega_a omega_b |F|^2 read (bilinear, see locate) at u = ((i - M/2) + g_b / 2,
 * (j - M/2) + g_a / 2) * s, s the magnification (x FFT samples per pixel for WRAP = 1), and adds
 * w[woff + ch] times that sum to out[ch * cstride + base + j * M + i] for every ch < C. */
__kernel void accumulate_scaled(__global const cplx_t *F, __global real_t *out, const int M, const int OS,
                                const int MF, const int PAD, const real_t s, const int base, const int cstride,
                                const int C, __global const real_t *w, const int woff, __global const real_t *node) {
    const int i = get_global_id(0), j = get_global_id(1);
    real_t acc = 0;
    for (int a = 0; a < OS; ++a) {
        real_t ty;
        const int y0 = locate(((real_t)(j - M / 2) + (real_t)0.5 * node[a]) * s, M, OS, PAD, node, &ty);
        real_t row = 0;
        for (int b = 0; b < OS; ++b) {
            real_t tx;
            const int x0 = locate(((real_t)(i - M / 2) + (real_t)0.5 * node[b]) * s, M, OS, PAD, node, &tx);
            row += node[OS + b] * ((1 - ty) * ((1 - tx) * abs2_at(F, MF, y0, x0) + tx * abs2_at(F, MF, y0, x0 + 1))
                                   + ty * ((1 - tx) * abs2_at(F, MF, y0 + 1, x0) + tx * abs2_at(F, MF, y0 + 1, x0 + 1)));
        }
        acc += node[OS + a] * row;
    }
    const size_t o = (size_t)base + (size_t)j * M + i;
    for (int ch = 0; ch < C; ++ch) out[(size_t)ch * cstride + o] += w[woff + ch] * acc;
}
