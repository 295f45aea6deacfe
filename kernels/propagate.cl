/* focalsweep: the 2D path of the PSF engine. Owned by src/focalsweep/psf/propagate.py (the engine that
 * walks the nodes is psf/engine.py).
 *
 * 1. pupil_average: the area-averaged complex pupil field of one wavelength, from sub-sample
 *    phases that the host reduced mod 2 pi in float64 (lens + spherical phases), inside the
 *    circular aperture: t[j, i] = mean over the S x S sub-samples of exp(i phase).
 *    pupil_ideal: an ideal lens's, each sample inside the rim summed in O(1) (per-axis moments).
 *    pupil_synth: the same average with the phases computed per sub-sample on the device (the
 *    built-in optics: an ideal lens, DOEs of rings and sectors), from a separable paraxial part the
 *    host reduced in float64 and small remainders.
 * 2. cgemm: C = A B for complex matrices, tiled through local memory (the matrix DFT onto the
 *    sensor window: T = t Bx, then F = By T).
 * 3. chirp_factors, intensity / pixel_locate / pixel_rows / accumulate_scaled: the shared-
 *    propagation path (one field per wavelength and psi = 1/u + 1/d node): DFT factors at d_ref
 *    times a residual chirp, and the pixel integral of the intensity (a Gauss-Legendre rule per
 *    pixel, one axis per pass; the field is computed at its nodes, read magnified by d_ref / d,
 *    bilinear between nodes) into every channel at once (a weights buffer).
 *    spread_cols / spread_rows: the gridding passes that decimate the chirped pupil to the band the
 *    window sees (one per axis), so the matrix DFT runs on a coarse grid.
 * 4. chirp_pad: the same node through a zero-padded FFT instead (large windows), read back by
 *    the same passes with WRAP = 1 and the FFT's pitch.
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

/* pupil_synth: the same area average, the sub-sample phases computed here (no host arrays of
 * N S x N S). The phase of sub-sample (r, c) is q[c] + q[r] + w(r^2) + the DOE level's phase:
 * eq = exp(i q) (N S,): the separable paraxial part pi x^2 (1/d - P) / lambda, its phase reduced mod
 *    2 pi in float64 by the host (P: an ideal lens's power, 0 for a DOE);
 * w: the non-paraxial remainder of the sensor sphere at d and of an ideal lens of focal length fi
 *    (fi = 0: none), k r^4 (1 / (2 fi (s_f + fi)^2) - 1 / (2 d (s_d + d)^2)), s = sqrt(r^2 + f^2)
 *    (no cancellation); smooth (at most a few rad over the aperture, 0.02 rad over a sample), so it
 *    is taken at the sample's centre and its change over the sample to second order;
 * elev[g L + l] = exp(i a h_full(g) l / L): the phase of level l of region g (the host: float64).
 * Sub-sample (r, c) sits at (mx, my) h, mx = 2 c + 1 - N S, h = half the sub-sample pitch, so r^2 =
 * m2 h^2 with the integer m2 = mx^2 + my^2 exact: every edge (the rim, ring edges, DOE level edges)
 * is an integer threshold on m2 that the host computed in float64, so a sub-sample's side of an edge
 * is decided exactly, as on the host (float32 r^2 misplaced about 1e-4 of them).
 * Sub-samples per side S = PS_S and PS_IDEAL = 1 (an ideal lens: no rings) are build options.
 * PS_LIST = 1: only the samples listed in list ((i, j) pairs; global size their count; no division
 * by N: Oclgrind's uninitialized-value check does not implement the freeze LLVM adds to one).
 * DOE (n_rings > 0): the ring from ring_thr (the outer edges of rings 0..n_rings-2), the sector from
 * atan2 rotated by twist per ring (per sample where its four corners agree for every ring, else per
 * sub-sample), region g = ring * n_sectors + sector; zone[4 g ..] = (offset of its focus's level-edge
 * thresholds in thr, their count, focal length mm, L / (p lambda_i) per mm). The number n of level
 * edges reached (m2 >= thr[j]) is estimated from psi L / p and corrected on the thresholds, then
 * followed along the row of sub-samples; the level is L - 1 - n mod L (floor(frac(-psi / p) L), as
 * LensDesign.level_of). par: h, k, d, fi (reals); ipar: NS^2 (the rim), L; par_twist: the twist (exact_t). */
#define PS_MAX_RINGS 8
#ifndef PS_S
#define PS_S 1
#endif
#ifndef PS_IDEAL
#define PS_IDEAL 0
#endif
#ifndef PS_LIST
#define PS_LIST 0
#endif

/* sin and cos of a moderate phase (|x| < 1e4 rad: the remainder w), branch-free (PoCL 3.0 calls a
 * scalar sincos: measured 20 ms of a 1024^2 pupil's 40). float32: x reduced by 2 pi (two-part
 * constant, the first exact in 8 bits), the half angle h in [-pi/2, pi/2] by Taylor polynomials to
 * degree 11 / 12 (truncation < 6e-8), then doubled: sin x = 2 sin h cos h, cos x = (cos h - sin h)
 * (cos h + sin h); measured in float32 over |x| <= 1e4: 4.5e-7 from float64 (the built-in float32
 * sincos: 7e-8). float64: the built-in. Each helper below is written once for a type T and made for
 * real_t and for pv_t, PI_VEC reals (pupil_ideal's lanes). */
#if FS_FP64
#define FS_SINCOS_MODERATE(NAME, T)                                                                   \
    inline void NAME(const T x, T *sn, T *cs) {                                                       \
        T s_, c_;                                                                                     \
        FS_SINCOS_OF(x, s_, c_);                                                                      \
        *sn = s_;                                                                                     \
        *cs = c_;                                                                                     \
    }
#else
#define FS_SINCOS_MODERATE(NAME, T)                                                                   \
    inline void NAME(const T x, T *sn, T *cs) {                                                       \
        const T n = rint(x * 0.15915494309189535f);                                                   \
        const T r = (x - n * 6.28125f) - n * 1.9353071795864769e-3f;                                  \
        const T h = 0.5f * r, h2 = h * h;                                                             \
        const T s = h * (1 + h2 * (-1.0f / 6 + h2 * (1.0f / 120 + h2 * (-1.0f / 5040 + h2 * (1.0f / 362880 \
                    + h2 * (-1.0f / 39916800))))));                                                   \
        const T c = 1 + h2 * (-0.5f + h2 * (1.0f / 24 + h2 * (-1.0f / 720 + h2 * (1.0f / 40320        \
                    + h2 * (-1.0f / 3628800 + h2 / 479001600)))));                                    \
        *sn = 2 * s * c;                                                                              \
        *cs = (c - s) * (c + s);                                                                      \
    }
#endif

/* w(r2) and dw/dr2 */
#define PS_REMAINDER(NAME, T)                                                                         \
    inline T NAME(const T r2, const real_t k, const real_t d, const real_t fi, T *slope) {            \
        const T sd = sqrt(r2 + d * d), ad = sd + d;                                                   \
        T w = -k * r2 * r2 / (2 * d * ad * ad);                                                       \
        T g = -k * r2 * (2 * ad - r2 / sd) / (2 * d * ad * ad * ad);                                  \
        if (fi > 0) {                                                                                 \
            const T sf = sqrt(r2 + fi * fi), af = sf + fi;                                            \
            w += k * r2 * r2 / (2 * fi * af * af);                                                    \
            g += k * r2 * (2 * af - r2 / sf) / (2 * fi * af * af * af);                               \
        }                                                                                             \
        *slope = g;                                                                                   \
        return w;                                                                                     \
    }

/* w at a sample's centre r2c = m2c h^2, its slope dw/dr2 there and its curvature d2w/dr2^2 over the sample */
#define PS_CENTRE(NAME, T, REMAINDER)                                                                 \
    inline T NAME(const T r2c, const int S, const real_t h2, const real_t k, const real_t d, const real_t fi, \
                  T *slope, T *curv) {                                                                \
        const real_t dr = (real_t)(4 * S * S) * h2;                                                   \
        T s_lo = 0, s_hi = 0;                                                                         \
        const T wc = REMAINDER(r2c, k, d, fi, slope);                                                 \
        if (S > 1) { /* one sub-sample sits at the centre: no change to follow */                    \
            REMAINDER(r2c + dr, k, d, fi, &s_hi);                                                     \
            REMAINDER(fmax(r2c - dr, (T)0), k, d, fi, &s_lo);                                         \
        }                                                                                             \
        *curv = (s_hi - s_lo) / (r2c + dr - fmax(r2c - dr, (T)0));                                    \
        return wc;                                                                                    \
    }

#ifndef PI_VEC
#define PI_VEC 1
#endif
#if PI_VEC == 8
typedef real8_t pv_t;
typedef int8 piv_t;
#define PV_REAL(x) convert_float8(x)
#define PV_LANES (int8)(0, 1, 2, 3, 4, 5, 6, 7)
#define PV_SELECT(a, b, c) select((a), (b), (c))
#elif PI_VEC == 1
typedef real_t pv_t;
typedef int piv_t;
#define PV_REAL(x) ((real_t)(x))
#define PV_LANES 0
#define PV_SELECT(a, b, c) ((c) ? (b) : (a)) /* (select on a double needs a long condition) */
#else
#error "PI_VEC must be 1 or 8"
#endif

FS_SINCOS_MODERATE(fs_sincos_moderate, real_t)
FS_SINCOS_MODERATE(pv_sincos_moderate, pv_t)
PS_REMAINDER(ps_remainder, real_t)
PS_REMAINDER(pv_remainder, pv_t)
PS_CENTRE(ps_centre, real_t, ps_remainder)
PS_CENTRE(pv_centre, pv_t, pv_remainder)

inline int ps_sector(const exact_t th0, const int ring, const exact_t twist, const int n_sectors) {
    /* th0 = atan2(y, x), in the widest precision the device has (a sub-sample on an edge, e.g. the
     * diagonal of a 45 degree twist, then falls on the side the float64 host puts it) */
    const exact_t two_pi = (exact_t)6.283185307179586;
    exact_t th = th0 - twist * ring;
    th -= two_pi * floor(th / two_pi);
    return min((int)(th * n_sectors / two_pi), n_sectors - 1);
}

inline int ps_follow(const int m2, int n, __global const real_t *zone, __global const int *thr, const int g) {
    /* n corrected to the number of region g's level edges that m2 reaches */
    const int off = (int)zone[4 * g], cnt = (int)zone[4 * g + 1];
    while (n > 0 && m2 < thr[off + n - 1]) --n;
    while (n < cnt && m2 >= thr[off + n]) ++n;
    return n;
}

inline int ps_levels_reached(const int m2, const real_t r2, __global const real_t *zone, __global const int *thr, const int g) {
    /* from the estimate psi L / p */
    const real_t f = zone[4 * g + 2];
    const int n = clamp((int)floor(r2 / (sqrt(r2 + f * f) + f) * zone[4 * g + 3]), 0, (int)zone[4 * g + 1]);
    return ps_follow(m2, n, zone, thr, g);
}

__kernel void pupil_synth(__global cplx_t *t, __global const cplx_t *eq, __global const int *list, __global const real_t *par,
                          __global const int *ipar, __global const int *ring_thr, __global const real_t *zone,
                          __global const cplx_t *elev, __global const int *thr, __global const exact_t *par_twist,
                          const int N, const int n_rings_in, const int n_sectors) {
#if PS_LIST /* the samples listed as (i, j) pairs: the rim's, after pupil_ideal */
    const int i = list[2 * get_global_id(0)], j = list[2 * get_global_id(0) + 1];
#else
    const int i = get_global_id(0), j = get_global_id(1);
#endif
    /* the sub-samples per side and the lens kind are compile-time constants (PS_S, PS_IDEAL): the
     * loops over them unroll */
    const int S = PS_S;
    const int n_rings = PS_IDEAL ? 0 : n_rings_in;
    const real_t h = par[0], k = par[1], d = par[2], fi = par[3];
    const int rim = ipar[0], L = ipar[1];
    const int NS = N * S;
    const exact_t twistx = par_twist[0];
    /* the sample's centre and the remainder there */
    const int mxc = S * (2 * i + 1) - NS, myc = S * (2 * j + 1) - NS;
    const int m2c = mxc * mxc + myc * myc;
    const real_t h2 = h * h;
    real_t slope, curv;
    const real_t wc = ps_centre((real_t)m2c * h2, S, h2, k, d, fi, &slope, &curv);
    /* the sector of every ring, where the sample's four corners agree on it */
    int sec[PS_MAX_RINGS];
    for (int e = 0; e < PS_MAX_RINGS; ++e) sec[e] = 0;
    int uniform = 1;
    if (n_rings > 0 && n_sectors > 1) {
        /* one sub-sample: its own atan2 is cheaper (a conditional, not &&: S is a build constant,
           and clang warns of a logical operator with a constant operand) */
        uniform = (S > 1) ? (n_rings <= PS_MAX_RINGS) : 0;
        if (uniform) {
            const exact_t t0 = atan2((exact_t)(myc - S), (exact_t)(mxc - S)), t1 = atan2((exact_t)(myc - S), (exact_t)(mxc + S));
            const exact_t t2 = atan2((exact_t)(myc + S), (exact_t)(mxc - S)), t3 = atan2((exact_t)(myc + S), (exact_t)(mxc + S));
            for (int e = 0; e < n_rings && uniform; ++e) {
                const int s0 = ps_sector(t0, e, twistx, n_sectors);
                sec[e] = s0;
                uniform = s0 == ps_sector(t1, e, twistx, n_sectors) && s0 == ps_sector(t2, e, twistx, n_sectors)
                       && s0 == ps_sector(t3, e, twistx, n_sectors);
            }
        }
    }
    cplx_t acc = (cplx_t)(0, 0);
    for (int aa = 0; aa < S; ++aa) {
        const int r = j * S + aa;
        const int my = 2 * r + 1 - NS;
        const cplx_t er = eq[r];
        cplx_t row = (cplx_t)(0, 0);
        int g_prev = -1, n = 0;
        for (int b = 0; b < S; ++b) {
            const int c = i * S + b;
            const int mx = 2 * c + 1 - NS;
            const int m2 = mx * mx + my * my;
            if (m2 <= rim) {
                const real_t dr2 = (real_t)(m2 - m2c) * h2;
                const real_t e = dr2 * (slope + (real_t)0.5 * curv * dr2); /* the remainder's change, |e| < 0.05 */
                cplx_t v = c_mul(eq[c], (cplx_t)(1 - e * e / 2, e - e * e * e / 6));
                if (n_rings > 0) {
                    int ring = 0;
                    for (int q = 0; q < n_rings - 1; ++q) ring += m2 >= ring_thr[q];
                    const int sector = n_sectors == 1 ? 0 : uniform ? sec[ring]
                                     : ps_sector(atan2((exact_t)my, (exact_t)mx), ring, twistx, n_sectors);
                    const int g = ring * n_sectors + sector;
                    n = g != g_prev ? ps_levels_reached(m2, (real_t)m2 * h2, zone, thr, g) : ps_follow(m2, n, zone, thr, g);
                    g_prev = g;
                    v = c_mul(v, elev[g * L + (L - 1 - n % L)]);
                }
                row += v;
            }
        }
        acc += c_mul(row, er);
    }
    real_t cs, sn;
    fs_sincos_moderate(wc, &sn, &cs);
    t[(size_t)j * N + i] = c_mul(acc, (cplx_t)(cs, sn)) * ((real_t)1 / (real_t)(S * S));
}

/* pupil_ideal: an ideal lens's pupil (PS_S sub-samples per side; par and eq as for pupil_synth),
 * each sample whose sub-samples all lie inside the rim (m2 <= rim) summed in O(1): with A = ax + ay,
 * ax = (mx^2 - mxc^2) h^2 (ay alike), the remainder's change over the sample e = slope A + (curv / 2) A^2
 * and pupil_synth's expansion of exp(i e) taken to third order in A, 1 + c1 A + c2 A^2 + c3 A^3, the
 * sum of eq[c] eq[r] A^n over the sample is the binomial sum of the per-axis moments
 * X_q(i) = sum_b eq[i S + b] ax_b^q (q = 0..3, the host's float64; rows and columns share the
 * table). PI_VEC = 8 (float32, N a multiple of 8): eight samples per work-item as vectors. It
 * differs from pupil_synth's loop by terms of (curv A^2)^2. Samples wholly outside (their
 * sub-sample nearest the centre, near2[i] + near2[j], beyond the rim): 0.
 * The samples the rim crosses are left to pupil_synth with PS_LIST = 1 (their list, from the host). */
__kernel void pupil_ideal(__global cplx_t *t, __global const real_t *mom, __global const int *near2, __global const real_t *par,
                          const int rim, const int N) {
    /* PI_VEC consecutive samples i0.. of row j per work-item (global size (N / PI_VEC, N)); mom is
     * planar: mom[q N + i] the real part of X_q at column i, mom[(4 + q) N + i] its imaginary part */
    const int i0 = get_global_id(0) * PI_VEC, j = get_global_id(1);
    const int S = PS_S, NS = N * S;
    const real_t h = par[0], k = par[1], d = par[2], fi = par[3];
    const piv_t mxc = S * (2 * (i0 + PV_LANES) + 1) - NS;
    const int myc = S * (2 * j + 1) - NS;
    /* near2[i]: the squared coordinate of column i's sub-sample nearest the axis (from the host: an
     * abs / max here compiles to intrinsics Oclgrind does not implement) */
#if PI_VEC == 8
    const piv_t lx2 = vload8(0, near2 + i0);
#else
    const piv_t lx2 = near2[i0];
#endif
    pv_t slope, curv;
    const pv_t wc = pv_centre(PV_REAL(mxc * mxc + myc * myc) * (h * h), S, h * h, k, d, fi, &slope, &curv);
#if PI_VEC == 8
#define MOM(q) vload8(0, mom + (size_t)(q) * N + i0)
#else
#define MOM(q) mom[(size_t)(q) * N + i0]
#endif
    /* X_q (this work-item's columns) and Y_q (row j), real and imaginary parts */
    const pv_t xr0 = MOM(0), xr1 = MOM(1), xr2 = MOM(2), xr3 = MOM(3), xi0 = MOM(4), xi1 = MOM(5), xi2 = MOM(6), xi3 = MOM(7);
#undef MOM
    const real_t yr0 = mom[j], yr1 = mom[N + j], yr2 = mom[2 * N + j], yr3 = mom[3 * N + j];
    const real_t yi0 = mom[4 * N + j], yi1 = mom[5 * N + j], yi2 = mom[6 * N + j], yi3 = mom[7 * N + j];
    /* products X_a Y_b */
#define XY_RE(a, b) (xr##a * yr##b - xi##a * yi##b)
#define XY_IM(a, b) (xr##a * yi##b + xi##a * yr##b)
    const pv_t s0r = XY_RE(0, 0), s0i = XY_IM(0, 0);
    const pv_t s1r = XY_RE(1, 0) + XY_RE(0, 1), s1i = XY_IM(1, 0) + XY_IM(0, 1);
    const pv_t s2r = XY_RE(2, 0) + 2 * XY_RE(1, 1) + XY_RE(0, 2), s2i = XY_IM(2, 0) + 2 * XY_IM(1, 1) + XY_IM(0, 2);
    const pv_t s3r = XY_RE(3, 0) + 3 * (XY_RE(2, 1) + XY_RE(1, 2)) + XY_RE(0, 3);
    const pv_t s3i = XY_IM(3, 0) + 3 * (XY_IM(2, 1) + XY_IM(1, 2)) + XY_IM(0, 3);
#undef XY_RE
#undef XY_IM
    /* acc = S0 + c1 S1 + c2 S2 + c3 S3, c1 = i slope, c2 = -slope^2 / 2 + i kap, c3 = -slope kap - i slope^3 / 6 */
    const pv_t kap = (real_t)0.5 * curv;
    const pv_t c2r = -slope * slope / 2, c3r = -slope * kap, c3i = -slope * slope * slope / 6;
    const pv_t ar = s0r - slope * s1i + (c2r * s2r - kap * s2i) + (c3r * s3r - c3i * s3i);
    const pv_t ai = s0i + slope * s1r + (c2r * s2i + kap * s2r) + (c3r * s3i + c3i * s3r);
    pv_t cs, sn;
    pv_sincos_moderate(wc, &sn, &cs);
    const real_t norm = (real_t)1 / (real_t)(S * S);
    const piv_t inside = lx2 + near2[j] <= rim;
    const pv_t vr = PV_SELECT((pv_t)0, (ar * cs - ai * sn) * norm, inside), vi = PV_SELECT((pv_t)0, (ar * sn + ai * cs) * norm, inside);
    __global real_t *o = (__global real_t *)t + 2 * ((size_t)j * N + i0);
#if PI_VEC == 8
    /* interleaved by shuffles (Oclgrind's uninitialized-value check reports the store of a vector
     * literal built from components: a false positive, see pupil_average) */
    vstore8(shuffle2(vr, vi, (uint8)(0, 8, 1, 9, 2, 10, 3, 11)), 0, o);
    vstore8(shuffle2(vr, vi, (uint8)(4, 12, 5, 13, 6, 14, 7, 15)), 0, o + 8);
#else
    o[0] = vr;
    o[1] = vi;
#endif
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

/* spread_cols / spread_rows: the two passes of the gridding that decimates the chirped pupil onto a
 * coarse grid (the matrix DFT then runs on it; GriddedDFT in propagate.py). A (Mc x T, complex) holds
 * the kernel's weights at the fine samples in coarse m's support times the residual chirp there,
 * A[m, tau] = W(m, tau) c[s_m + tau], starting at s_m = start[m] (zero past the fine grid); the
 * pupil is square and the chirp separable, so both axes use the same A.
 * spread_cols: out[m, x] = sum_tau A[m, tau] in[s_m + tau, x], in (Nr x Nx), out (Mc x Nx); the
 *   work-items along x read consecutive addresses with the same weight (global size (Nx, Mc)).
 * spread_rows: out[y, m] = sum_tau A[m, tau] in[y, s_m + tau], in (Ny x Nin), out (Ny x Mc); run
 *   second, on the column pass's Mc rows rather than the pupil's N (global size (Mc, Ny)). */
#ifndef SPREAD_VEC
#define SPREAD_VEC 1
#endif
/* SPREAD_VEC = 4: four consecutive x per work-item as one real8_t (Nx a multiple of 4, the global
 * size (Nx / 4, Mc)): explicit vectors, since a CPU runtime that vectorizes the innermost loop
 * would otherwise vectorize the tau loop, across rows. The host uses it in float32 only (PoCL 3.0
 * builds a program without kernels from double8 loads on a CPU without AVX-512). */
__kernel void spread_cols(__global const cplx_t *in, __global const cplx_t *A, __global const int *start,
                          __global cplx_t *out, const int Nx, const int T) {
    const int x = get_global_id(0), m = get_global_id(1);
    const int s0 = start[m];
#if SPREAD_VEC == 4
    __global const real_t *src = (__global const real_t *)in + (size_t)s0 * 2 * Nx + 8 * x;
    real8_t acc = (real8_t)(0);
    for (int tau = 0; tau < T; ++tau) {
        const cplx_t a = A[(size_t)m * T + tau];
        const real8_t v = vload8(0, src + (size_t)tau * 2 * Nx);
        const real8_t vs = v.s10325476; /* (im, re) of each */
        acc += a.x * v + a.y * vs * (real8_t)(-1, 1, -1, 1, -1, 1, -1, 1);
    }
    vstore8(acc, 0, (__global real_t *)out + (size_t)m * 2 * Nx + 8 * x);
#else
    cplx_t acc = (cplx_t)(0, 0);
    for (int tau = 0; tau < T; ++tau) acc += c_mul(A[(size_t)m * T + tau], in[(size_t)(s0 + tau) * Nx + x]);
    out[(size_t)m * Nx + x] = acc;
#endif
}

__kernel void spread_rows(__global const cplx_t *in, __global const cplx_t *A, __global const int *start,
                          __global cplx_t *out, const int Nin, const int Mc, const int T) {
    const int m = get_global_id(0), y = get_global_id(1);
    const int s0 = start[m];
    __global const cplx_t *row = in + (size_t)y * Nin + s0;
    cplx_t acc = (cplx_t)(0, 0);
    for (int tau = 0; tau < T; ++tau) acc += c_mul(A[(size_t)m * T + tau], row[tau]);
    out[(size_t)y * Mc + m] = acc;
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

/* |F|^2 of a field, once per field: the pixel integrals then read intensities (each sample is read
 * by up to four bilinear reads per node of every read of the field). Global size (n,). */
__kernel void intensity(__global const cplx_t *F, __global real_t *I) {
    const size_t k = get_global_id(0);
    I[k] = c_abs2(F[k]);
}

/* |F|^2 at (r, c) from the intensity I = |F|^2: zero outside the window grid; periodic for the FFT. */
inline real_t abs2_at(__global const real_t *I, const int MF, int r, int c) {
#if WRAP
    r = ((r % MF) + MF) % MF;
    c = ((c % MF) + MF) % MF;
    return I[(size_t)r * MF + c];
#else
    return (r >= 0 && r < MF && c >= 0 && c < MF) ? I[(size_t)r * MF + c] : (real_t)0;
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

/* The pixel integral of |F|^2 by a Gauss-Legendre rule, in two passes (the rule and the bilinear
 * reads are separable): node holds the OS nodes g of a pixel in [-1, 1], then their weights scaled
 * to sum OS (omega). Pixel (i, j) of the window at sensor distance d sums omega_a omega_b |F|^2
 * read (bilinear, see locate) at u = ((i - M/2) + g_b / 2, (j - M/2) + g_a / 2) * s, s the
 * magnification (x FFT samples per pixel for WRAP = 1), and adds w[woff + ch] times that sum to
 * out[ch * cstride + base + j * M + i] for every ch < C. The nodes per pixel side, OS = ACC_OS,
 * are a build option (the loops over the nodes unroll). */
#ifndef ACC_OS
#define ACC_OS 3
#endif

/* Where node b of window pixel i reads F (see locate), for both axes (the window is square and
 * both are magnified alike): li[i OS + b] the sample below, lt[i OS + b] the fraction to the next.
 * Global size (M OS,). */
__kernel void pixel_locate(__global int *li, __global real_t *lt, const int M, const int PAD, const real_t s,
                           __global const real_t *node) {
    const int k = get_global_id(0);
    const int OS = ACC_OS, i = k / ACC_OS, b = k - i * ACC_OS;
    real_t t;
    li[k] = locate(((real_t)(i - M / 2) + (real_t)0.5 * node[b]) * s, M, OS, PAD, node, &t);
    lt[k] = t;
}

/* Pass 1: every row y of the intensity I (MF x MF, from the intensity kernel) integrated along x
 * over each window pixel i: R[y, i] = sum_b omega_b I(y, x) read at pixel_locate's places.
 * Global size (M, MF). */
__kernel void pixel_rows(__global const real_t *I, __global real_t *R, __global const int *li,
                         __global const real_t *lt, const int M, const int MF, __global const real_t *node) {
    const int i = get_global_id(0), y = get_global_id(1);
    const int OS = ACC_OS;
    real_t row = 0;
    for (int b = 0; b < OS; ++b) {
        const int x0 = li[i * OS + b];
        const real_t tx = lt[i * OS + b];
        row += node[OS + b] * ((1 - tx) * abs2_at(I, MF, y, x0) + tx * abs2_at(I, MF, y, x0 + 1));
    }
    R[(size_t)y * M + i] = row;
}

/* R[y, i]: zero outside the window grid's MF rows; periodic for the FFT. */
inline real_t row_at(__global const real_t *R, const int M, const int MF, int y, const int i) {
#if WRAP
    y = ((y % MF) + MF) % MF;
    return R[(size_t)y * M + i];
#else
    return (y >= 0 && y < MF) ? R[(size_t)y * M + i] : (real_t)0;
#endif
}

/* Pass 2: the rows of pass 1 (R: MF x M) integrated along y over each window pixel j, times the
 * weights, into the table. Global size (M, M). */
__kernel void accumulate_scaled(__global const real_t *R, __global real_t *out, __global const int *li,
                                __global const real_t *lt, const int M, const int MF, const int base,
                                const int cstride, const int C, __global const real_t *w, const int woff,
                                __global const real_t *node) {
    const int i = get_global_id(0), j = get_global_id(1);
    const int OS = ACC_OS;
    real_t acc = 0;
    for (int a = 0; a < OS; ++a) {
        const int y0 = li[j * OS + a];
        const real_t ty = lt[j * OS + a];
        acc += node[OS + a] * ((1 - ty) * row_at(R, M, MF, y0, i) + ty * row_at(R, M, MF, y0 + 1, i));
    }
    const size_t o = (size_t)base + (size_t)j * M + i;
    for (int ch = 0; ch < C; ++ch) out[(size_t)ch * cstride + o] += w[woff + ch] * acc;
}
