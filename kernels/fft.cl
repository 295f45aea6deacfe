/* focalsweep: helpers that let a complex-only FFT (reikna) serve real transforms.
 * Owned by src/focalsweep/fft.py. Arrays are C-ordered (batch, ny, nx), batch folded into ny. */
#include "common.h"

/* x real (rows, nx) -> z complex (rows, nx), imaginary part zero. */
__kernel void real_to_complex(__global const real_t *x, __global cplx_t *z) {
    size_t i = get_global_id(0);
    /* two scalar stores: Oclgrind's uninitialized-value check took the vector (x[i], 0), built
     * from an undefined vector, for uninitialized */
    __global real_t *zr = (__global real_t *)z;
    zr[2 * i] = x[i];
    zr[2 * i + 1] = (real_t)0;
}

/* Full spectrum z (rows, nx) -> half spectrum h (rows, nh), nh = nx/2 + 1. */
__kernel void crop_half(__global const cplx_t *z, __global cplx_t *h, const int nx, const int nh) {
    size_t j = get_global_id(0), r = get_global_id(1);
    h[r * nh + j] = z[r * nx + j];
}

/* Half spectrum h (batch, ny, nh) -> full Hermitian spectrum z (batch, ny, nx):
 * z[k, j] = h[k, j] for j < nh, else conj(h[(ny - k) % ny, nx - j]). */
__kernel void hermitian_expand(__global const cplx_t *h, __global cplx_t *z,
                               const int ny, const int nx, const int nh) {
    int j = get_global_id(0), k = get_global_id(1), b = get_global_id(2);
    size_t hb = (size_t)b * ny * nh, zb = (size_t)b * ny * nx;
    cplx_t v;
    if (j < nh) {
        v = h[hb + (size_t)k * nh + j];
    } else {
        int kk = (ny - k) % ny;
        v = c_conj(h[hb + (size_t)kk * nh + (nx - j)]);
    }
    z[zb + (size_t)k * nx + j] = v;
}

/* Real part of z into x. */
__kernel void take_real(__global const cplx_t *z, __global real_t *x) {
    size_t i = get_global_id(0);
    x[i] = z[i].x;
}
