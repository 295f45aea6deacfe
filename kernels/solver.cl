/* focalsweep: ADMM / Split Bregman updates for TV (Eq. 4) and TV + cross-channel (Eq. 5)
 * deconvolution. Owned by src/focalsweep/solve/engine.py.
 *
 * All arrays are C-ordered and batched over channels c:
 *   img  (C, H, W)        current estimate i_c
 *   ref  (C, H, W)        reference images i_m^d (the Eq. 4 results, or img itself to refresh)
 *   u    (C, 2, H, W)     scaled dual of z = D i (TV term)
 *   v    (C, M, 2, H, W)  scaled duals of w_m = D i_c - D i_m (cross-channel terms)
 *   q    (C, 2, H, W)     (z - u) + sum_m (w_m + D i_m - v_m), the i-update's right-hand field
 *   refs (C, M)           reference channel per (c, m), -1 for none
 * Unknown boundaries (Almeida & Figueiredo 2013), when unk != 0:
 *   kx   (C, H, W)        K x from the previous i-update
 *   dv   (C, H, W)        scaled dual of the slack v = K x
 *   wb   (C, H, W)        alpha * M * b   (M: 1 where observed, 0 in the pad)
 *   wm   (H, W)           alpha * M
 *   s    (C, H, W)        v - dv, the data part of the next i-update's right-hand side
 * D is the forward difference with periodic wrap on the (padded) grid.
 */
#include "common.h"

inline void shrink2(real_t tx, real_t ty, real_t kappa, int iso, real_t *zx, real_t *zy) {
    if (iso) {
        real_t mag = sqrt(tx * tx + ty * ty);
        real_t s = mag > kappa ? (real_t)1 - kappa / mag : (real_t)0;
        *zx = s * tx;
        *zy = s * ty;
    } else {
        *zx = copysign(fmax(fabs(tx) - kappa, (real_t)0), tx);
        *zy = copysign(fmax(fabs(ty) - kappa, (real_t)0), ty);
    }
}

/* One fused pass: gradient of img, TV shrinkage + dual update, cross-channel shrinkage toward
 * the reference gradients + dual updates, the field q for the next i-update and, for unknown
 * boundaries, the pointwise data-slack update. kb = beta / rho, kg = gamma / rho.
 * Global size (W, H, C). */
__kernel void admm_shrink(__global const real_t *img, __global const real_t *ref,
                          __global real_t *u, __global real_t *v, __global real_t *q,
                          __global const int *refs, const int M, const int H, const int W,
                          const real_t kb, const real_t kg, const int iso,
                          const int unk, __global const real_t *kx, __global real_t *dv,
                          __global const real_t *wb, __global const real_t *wm,
                          __global real_t *s, const real_t rho_v) {
    const int x = get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    const size_t hw = (size_t)H * W;
    const size_t p = (size_t)y * W + x;
    const size_t xp = (size_t)y * W + (x + 1 == W ? 0 : x + 1);
    const size_t yp = (size_t)(y + 1 == H ? 0 : y + 1) * W + x;
    __global const real_t *ic = img + (size_t)c * hw;
    const real_t gx = ic[xp] - ic[p];
    const real_t gy = ic[yp] - ic[p];

    __global real_t *uc = u + (size_t)c * 2 * hw;
    real_t tx = gx + uc[p], ty = gy + uc[hw + p];
    real_t zx, zy;
    shrink2(tx, ty, kb, iso, &zx, &zy);
    real_t ux = tx - zx, uy = ty - zy;
    uc[p] = ux;
    uc[hw + p] = uy;
    real_t qx = zx - ux, qy = zy - uy;

    for (int m = 0; m < M; ++m) {
        const int r = refs[c * M + m];
        if (r < 0) continue;
        __global const real_t *im = ref + (size_t)r * hw;
        const real_t rx = im[xp] - im[p];
        const real_t ry = im[yp] - im[p];
        __global real_t *vc = v + ((size_t)c * M + m) * 2 * hw;
        real_t sx = gx - rx + vc[p], sy = gy - ry + vc[hw + p];
        real_t wx, wy;
        shrink2(sx, sy, kg, iso, &wx, &wy);
        real_t vx = sx - wx, vy = sy - wy;
        vc[p] = vx;
        vc[hw + p] = vy;
        qx += wx + rx - vx;
        qy += wy + ry - vy;
    }
    __global real_t *qc = q + (size_t)c * 2 * hw;
    qc[p] = qx;
    qc[hw + p] = qy;

    if (unk) {
        const size_t cp = (size_t)c * hw + p;
        const real_t t = kx[cp] + dv[cp];
        const real_t vv = (wb[cp] + rho_v * t) / (wm[p] + rho_v);
        const real_t d = t - vv;
        dv[cp] = d;
        s[cp] = vv - d;
    }
}

/* r = D^T q (the negative divergence, periodic). Global size (W, H, C). */
__kernel void admm_divergence(__global const real_t *q, __global real_t *r, const int H, const int W) {
    const int x = get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    const size_t hw = (size_t)H * W;
    const size_t p = (size_t)y * W + x;
    const size_t xm = (size_t)y * W + (x == 0 ? W - 1 : x - 1);
    const size_t ym = (size_t)(y == 0 ? H - 1 : y - 1) * W + x;
    __global const real_t *qx = q + (size_t)c * 2 * hw;
    __global const real_t *qy = qx + hw;
    r[(size_t)c * hw + p] = (qx[xm] - qx[p]) + (qy[ym] - qy[p]);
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
