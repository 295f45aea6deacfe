/* focalsweep: shared OpenCL definitions.
 * FS_FP64 (0/1) is set by the host (device.py) from the chosen precision, FS_HAS_FP64 from the device. */
#ifndef FOCALSWEEP_COMMON_H
#define FOCALSWEEP_COMMON_H

#if FS_FP64
#if defined(cl_khr_fp64)
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#elif !defined(__opencl_c_fp64)
#error "FS_FP64=1 on a device without double precision (cl_khr_fp64): choose precision float32"
#endif
typedef double real_t;
typedef double2 cplx_t;
typedef double8 real8_t;
#else
typedef float real_t;
typedef float2 cplx_t;
typedef float8 real8_t;
#endif

/* exact_t: the widest real the device has (FS_HAS_FP64, set by the host from the device), for the
 * few decisions a float32 kernel must take as the float64 host does (which side of a sector edge
 * a pupil sub-sample lies on) */
#if FS_FP64 || FS_HAS_FP64
#if defined(cl_khr_fp64) && !FS_FP64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#endif
typedef double exact_t;
#else
typedef float exact_t;
#endif

/* sn = sin(x), cs = cos(x). sincos is 1.65x faster than cos + sin on PoCL (same on Intel); the host
 * sets FS_SINCOS=0 on Oclgrind, whose uninitialized-value check cannot follow sincos's pointer. */
#ifndef FS_SINCOS
#define FS_SINCOS 1
#endif
#if FS_SINCOS
#define FS_SINCOS_OF(x, sn, cs) ((sn) = sincos((x), &(cs)))
#else
#define FS_SINCOS_OF(x, sn, cs) ((sn) = sin(x), (cs) = cos(x))
#endif

inline cplx_t c_mul(cplx_t a, cplx_t b) {
    return (cplx_t)(a.x * b.x - a.y * b.y, a.x * b.y + a.y * b.x);
}
inline cplx_t c_conj(cplx_t a) { return (cplx_t)(a.x, -a.y); }
inline real_t c_abs2(cplx_t a) { return a.x * a.x + a.y * a.y; }

#endif
