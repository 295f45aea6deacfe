/* focalsweep: ADMM / Split Bregman updates for TV (Eq. 4) and TV + cross-channel (Eq. 5)
 * deconvolution. Owned by src/focalsweep/solve/engine.py.
 *
 * All arrays are C-ordered and batched over channels c:
 *   img  (C, H, W)        current estimate i_c
 *   ref  (C, H, W)        reference images i_m^d (the Eq. 4 results, or img itself to refresh)
 *   u    (C, 2, H, W)     scaled dual of z = D i (TV term)
 *   v    (C, MS, 2, H, W) scaled duals of w_m = D i_c - D i_m (cross-channel terms)
 *   q    (C, 2, H, W)     (z - u) + sum_m (w_m + D i_m - v_m), the i-update's right-hand field
 *   refs (C, MS)          reference channels of c (the first NREF of row c are used)
 * Unknown boundaries (Almeida & Figueiredo 2013), when unk != 0:
 *   kx   (C, H, W)        K x from the previous i-update
 *   dv   (C, H, W)        scaled dual of the slack v = K x
 *   wb   (C, H, W)        alpha * M * b   (M: 1 where observed, 0 in the pad)
 *   wm   (H, W)           alpha * M
 *   s    (C, H, W)        v - dv, the data part of the next i-update's right-hand side
 * D is the forward difference with periodic wrap on the (padded) grid.
 */
#include "common.h"

/* Specialisation (set by the host): NREF references of the channel(s) in this launch, ISO
 * isotropic TV, UNK unknown boundaries, VEC pixels per work-item (8 when W % 8 == 0, else 1).
 * Compile-time constants and branch-free bodies let the compiler unroll, and explicit float8
 * arithmetic vectorises on CPUs: measured on PoCL, runtime flags plus a runtime reference loop
 * ran 2-3x slower, and the scalar body 2.5x slower than the float8 one (sqrt, division and fmax
 * kept PoCL's implicit vectoriser from working). The host launches channels with different
 * reference counts separately (global offset in z). */
#ifndef NREF
#define NREF 0
#endif
#ifndef ISO
#define ISO 1
#endif
#ifndef UNK
#define UNK 0
#endif
#ifndef VEC
#define VEC 1
#endif

#if VEC == 8
typedef real8_t rv;
/* Plain vector loads and stores: every offset is a multiple of 8 elements (x % 8 == 0, W % 8 == 0)
 * and buffers are aligned to CL_DEVICE_MEM_BASE_ADDR_ALIGN, so a real8_t pointer is aligned.
 * PoCL 3.0 compiled vload8 / vstore8 as out-of-line calls (84 per work-item, seen in the cached
 * binary): this kernel took 25-34 ms at 3 x 1080 x 1440 with two references, 11-15 ms with the
 * casts, bit-identical results. */
#define LD(ptr, i) (*(__global const rv *)((ptr) + (i)))
#define ST(val, ptr, i) (*(__global rv *)((ptr) + (i)) = (val))
/* values at x+1 .. x+8 of the row starting at row, periodic in x */
inline rv ld_right(__global const real_t *row, int x, int W, rv here) {
    const real_t next = row[x + 8 < W ? x + 8 : 0];
    /* one component at a time: Oclgrind's uninitialized-value check crashed on a vector built
     * from multi-component swizzles (here.s1234, here.s567) */
    return (rv)(here.s1, here.s2, here.s3, here.s4, here.s5, here.s6, here.s7, next);
}
/* values at x-1 .. x+6, periodic in x: the rotated vector with its first component replaced
 * (Oclgrind's uninitialized-value check reported (rv)(prev, here.s0, ..., here.s6) and a shuffle of
 * two loaded vectors as uninitialized, and crashed on here.s70123456; this form is clean) */
inline rv ld_left(__global const real_t *row, int x, int W, rv here) {
    rv out = (rv)(here.s7, here.s0, here.s1, here.s2, here.s3, here.s4, here.s5, here.s6);
    out.s0 = row[x == 0 ? W - 1 : x - 1];
    return out;
}
#elif VEC == 1
typedef real_t rv;
#define LD(ptr, i) (ptr)[i]
#define ST(val, ptr, i) ((ptr)[i] = (val))
inline rv ld_right(__global const real_t *row, int x, int W, rv here) {
    return row[x + 1 == W ? 0 : x + 1];
}
inline rv ld_left(__global const real_t *row, int x, int W, rv here) {
    return row[x == 0 ? W - 1 : x - 1];
}
#else
#error "VEC must be 1 or 8"
#endif

/* isotropic shrinkage factor of the 2-vector (tx, ty): max(1 - kappa / |t|, 0) */
/* fmax as a compare and select (PoCL 3.0 called fmax(float8) out of line). Its second operand is
 * a constant here, so the values are fmax's, NaN included: fmax(NaN, b) = b = (NaN > b ? NaN : b). */
inline rv vmax(rv a, rv b) { return a > b ? a : b; }
inline rv iso_scale(rv tx, rv ty, real_t kappa) {
    const rv mag = sqrt(tx * tx + ty * ty);
    return vmax((rv)(1) - kappa / vmax(mag, (rv)(1e-30)), (rv)(0));
}
/* anisotropic (per component) soft threshold */
inline rv soft(rv t, real_t kappa) { return copysign(fmax(fabs(t) - kappa, (rv)(0)), t); }

/* the shrinkage of a gradient pair: isotropic (ISO) or per component */
inline void shrink2(rv tx, rv ty, real_t kappa, rv *zx, rv *zy) {
#if ISO
    const rv sc = iso_scale(tx, ty, kappa);
    *zx = sc * tx;
    *zy = sc * ty;
#else
    *zx = soft(tx, kappa);
    *zy = soft(ty, kappa);
#endif
}

/* One fused pass: gradient of img, TV shrinkage + dual update, cross-channel shrinkage toward
 * the reference gradients + dual updates, the field q for the next i-update and, for unknown
 * boundaries, the pointwise data-slack update. kb = beta / rho, kg = gamma / rho.
 * Global size (W / VEC, H, channels in this launch). */
__kernel void admm_shrink(__global const real_t *img, __global const real_t *ref,
                          __global real_t *u, __global real_t *v, __global real_t *q,
                          __global const int *refs, const int ms, const int H, const int W,
                          const real_t kb, const real_t kg,
                          __global const real_t *kx, __global real_t *dv,
                          __global const real_t *wb, __global const real_t *wm,
                          __global real_t *s, const real_t rho_v) {
    const int x = get_global_id(0) * VEC, y = get_global_id(1), c = get_global_id(2);
    const size_t hw = (size_t)H * W;
    const size_t rowp = (size_t)y * W;
    const size_t p = rowp + x;
    const size_t yp = (size_t)(y + 1 == H ? 0 : y + 1) * W + x;
    __global const real_t *ic = img + (size_t)c * hw;
    const rv i0 = LD(ic, p);
    const rv gx = ld_right(ic + rowp, x, W, i0) - i0;
    const rv gy = LD(ic, yp) - i0;

    __global real_t *uc = u + (size_t)c * 2 * hw;
    const rv tx = gx + LD(uc, p), ty = gy + LD(uc, hw + p);
    rv zx, zy;
    shrink2(tx, ty, kb, &zx, &zy);
    const rv ux = tx - zx, uy = ty - zy;
    ST(ux, uc, p);
    ST(uy, uc, hw + p);
    rv qx = zx - ux, qy = zy - uy;

#if NREF > 0
    for (int m = 0; m < NREF; ++m) {
        const int r = refs[c * ms + m];
        __global const real_t *im = ref + (size_t)r * hw;
        const rv r0 = LD(im, p);
        const rv rx = ld_right(im + rowp, x, W, r0) - r0;
        const rv ry = LD(im, yp) - r0;
        __global real_t *vc = v + ((size_t)c * ms + m) * 2 * hw;
        const rv sx = gx - rx + LD(vc, p), sy = gy - ry + LD(vc, hw + p);
        rv wx, wy;
        shrink2(sx, sy, kg, &wx, &wy);
        const rv vx = sx - wx, vy = sy - wy;
        ST(vx, vc, p);
        ST(vy, vc, hw + p);
        qx += wx + rx - vx;
        qy += wy + ry - vy;
    }
#endif
    __global real_t *qc = q + (size_t)c * 2 * hw;
    ST(qx, qc, p);
    ST(qy, qc, hw + p);

#if UNK
    {
        const size_t cp = (size_t)c * hw + p;
        const rv t = LD(kx, cp) + LD(dv, cp);
        const rv vv = (LD(wb, cp) + rho_v * t) / (LD(wm, p) + rho_v);
        const rv d = t - vv;
        ST(d, dv, cp);
        ST(vv - d, s, cp);
    }
#endif
}

/* r = D^T q (the negative divergence, periodic), VEC pixels per work-item (as admm_shrink).
 * Global size (W / VEC, H, C). Measured 8 wide against 1 wide: see bench/results/kernels-*.md. */
__kernel void admm_divergence(__global const real_t *q, __global real_t *r, const int H, const int W) {
    const int x = get_global_id(0) * VEC, y = get_global_id(1), c = get_global_id(2);
    const size_t hw = (size_t)H * W;
    const size_t rowp = (size_t)y * W;
    const size_t p = rowp + x;
    const size_t ym = (size_t)(y == 0 ? H - 1 : y - 1) * W + x;
    __global const real_t *qx = q + (size_t)c * 2 * hw;
    __global const real_t *qy = qx + hw;
    const rv here = LD(qx, p);
    ST((ld_left(qx + rowp, x, W, here) - here) + (LD(qy, ym) - LD(qy, p)), r + (size_t)c * hw, p);
}

/* Closed-form i-update in the Fourier domain (half spectrum, in place on R):
 * I = (alpha conj(K) B + rho FFT(D^T q)) / (alpha |K|^2 + rho (1 + M_c) |D|^2).
 * ktb = alpha conj(K) B and den are precomputed per channel. Global size (n,). */
__kernel void admm_fourier(__global const cplx_t *ktb, __global const real_t *den,
                           __global cplx_t *R, const real_t rho) {
    const size_t i = get_global_id(0);
    const real_t inv = (real_t)1 / den[i];
    R[i] = (ktb[i] + rho * R[i]) * inv;
}

/* Unknown-boundary i-update (half spectra, in place):
 * X = (rho_v conj(K) S + rho R) / (rho_v |K|^2 + rho (1 + M_c) |D|^2) -> R,  K X -> S.
 * Global size (n,). */
__kernel void admm_fourier_unknown(__global const cplx_t *otf, __global const real_t *den,
                                   __global cplx_t *R, __global cplx_t *S,
                                   const real_t rho, const real_t rho_v) {
    const size_t i = get_global_id(0);
    const cplx_t k = otf[i];
    const cplx_t x = (rho_v * c_mul(c_conj(k), S[i]) + rho * R[i]) * ((real_t)1 / den[i]);
    R[i] = x;
    S[i] = c_mul(k, x);
}

/* x[i] = 0: a kernel rather than clEnqueueFillBuffer, whose writes Oclgrind's uninitialized-value
 * check does not count (it then reported every dual update as using uninitialized memory).
 * Global size (n,). */
__kernel void set_zero(__global real_t *x) { x[get_global_id(0)] = (real_t)0; }

/* y[i] = x[i]: a kernel rather than clEnqueueCopyBuffer, for the same reason as set_zero (Oclgrind
 * does not carry the copied values' initialization through a buffer copy). Global size (n,). */
__kernel void copy_real(__global const real_t *x, __global real_t *y) { y[get_global_id(0)] = x[get_global_id(0)]; }

/* ---- per-image preparation on the device (ADMMEngine.load): the edge taper, the observed data
 * and the OTF products, in the engine's precision instead of float64 on the host per image ---- */

/* wb = m b per channel: the data on the observed pixels (m: 1 observed, 0 in the pad).
 * Global size (H * W, C). */
__kernel void mask_data(__global const real_t *m, __global const real_t *b, __global real_t *wb) {
    const size_t p = get_global_id(0), i = get_global_id(1) * get_global_size(0) + p;
    wb[i] = m[p] * b[i];
}

/* x = w x + (1 - w) y per channel: the edge taper of the mirror-padded data x toward its blur y
 * (w: 1 on the image, a raised cosine down to 0 across the pad). Global size (H * W, C). */
__kernel void taper_blend(__global real_t *x, __global const real_t *y, __global const real_t *w) {
    const size_t p = get_global_id(0), i = get_global_id(1) * get_global_size(0) + p;
    const real_t a = w[p];
    x[i] = a * x[i] + ((real_t)1 - a) * y[i];
}

/* X = K X (conj == 0) or conj(K) X (conj != 0), half spectra in place. Global size (n,). */
__kernel void otf_apply(__global const cplx_t *otf, __global cplx_t *X, const int conj) {
    const size_t i = get_global_id(0);
    const cplx_t k = otf[i];
    X[i] = c_mul(conj ? c_conj(k) : k, X[i]);
}

/* x = s x. Global size (n,). */
__kernel void scale_real(__global real_t *x, const real_t s) { x[get_global_id(0)] *= s; }
