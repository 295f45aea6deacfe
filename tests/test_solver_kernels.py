"""Each kernel of kernels/solver.cl against the numpy float64 reference, and whole solves."""

from __future__ import annotations

import numpy as np
import pyopencl.array as cla
import pytest

from focalsweep.runtime import fft
from focalsweep.runtime.typed_kernels import KernelFile
from focalsweep.solve import reference as ref
from focalsweep.solve.boundary import prepare
from focalsweep.solve.engine import ADMMEngine, shrink_width

pytestmark = [pytest.mark.device_matrix]

RNG = np.random.default_rng(7)


def _disk(r):
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    p = (x**2 + y**2 <= r * r).astype(float)
    return p / p.sum()


def _tol(dev, f64=1e-12, f32=2e-5):
    return f64 if dev.precision == "float64" else f32


@pytest.fixture(params=["float32", "float64"])
def dev(request, device):
    """Each kernel at both precisions; float64 only where the device has it (an fp32-only device,
    or FOCALSWEEP_DISABLE_FP64=1, still runs every float32 case)."""
    return device if request.param == "float32" else request.getfixturevalue("device64")


@pytest.mark.oclgrind
@pytest.mark.parametrize("iso", [1, 0])
@pytest.mark.parametrize("unk", [0, 1])
@pytest.mark.parametrize("W, vec", [(13, 1), (24, 8), (8, 8)])
def test_admm_shrink_kernel(dev, iso, unk, W, vec):
    from focalsweep.solve.engine import shrink_width

    vec = min(vec, shrink_width(dev, W))  # the width the engine runs (float64: 1, solve/engine.py says why)
    C, M, H = 3, 2, 9
    rdt = dev.real_dtype
    img, refimg = RNG.standard_normal((2, C, H, W))
    u = RNG.standard_normal((C, 2, H, W)) * 0.1
    v = RNG.standard_normal((C, M, 2, H, W)) * 0.1
    refs = np.array([[1, 2], [2, 0], [0, 1]], np.int32)
    kb, kg, rho_v = 0.3, 0.2, 5.0
    kx, dv, wb = RNG.standard_normal((3, C, H, W))
    wm = (RNG.random((H, W)) > 0.3) * 7.0
    u_ref, v_ref, q_ref = ref.shrink_step(img, refimg, u, v, refs, kb, kg, bool(iso))
    dv_ref, s_ref = ref.data_step(kx, dv, wb, wm, rho_v)
    q = dev.queue
    d = {k: cla.to_device(q, np.ascontiguousarray(a).astype(rdt)) for k, a in
         dict(img=img, ref=refimg, u=u, v=v, kx=kx, dv=dv, wb=wb, wm=wm).items()}
    qf = cla.empty(q, (C, 2, H, W), rdt)
    s = cla.zeros(q, (C, H, W), rdt)
    KernelFile(dev, "solver.cl").get("admm_shrink", NREF=M, ISO=iso, UNK=unk, VEC=vec)(
        (W // vec, H, C), None, **d, q=qf, refs=cla.to_device(q, refs), ms=M, H=H, W=W, kb=kb, kg=kg, s=s, rho_v=rho_v)
    tol = _tol(dev)
    np.testing.assert_allclose(d["u"].get(), u_ref, atol=tol)
    np.testing.assert_allclose(qf.get(), q_ref, atol=tol)
    np.testing.assert_allclose(d["v"].get(), v_ref, atol=tol)
    if unk:
        np.testing.assert_allclose(d["dv"].get(), dv_ref, atol=tol)
        np.testing.assert_allclose(s.get(), s_ref, atol=tol)
    else:
        np.testing.assert_array_equal(d["dv"].get(), dv.astype(rdt))


@pytest.mark.oclgrind
@pytest.mark.parametrize("vec", [1, 8])
def test_divergence_is_adjoint_of_gradient(dev, vec):
    C, H, W = 2, 7, 10 if vec == 1 else 24
    if vec == 8 and shrink_width(dev, W) != 8:
        pytest.skip("8-wide kernels run in float32 only (engine.shrink_width)")
    rdt = dev.real_dtype
    qf = RNG.standard_normal((C, 2, H, W))
    r = cla.empty(dev.queue, (C, H, W), rdt)
    KernelFile(dev, "solver.cl").get("admm_divergence", VEC=vec)((W // vec, H, C), None,
                                                                cla.to_device(dev.queue, qf.astype(rdt)), r, H, W)
    np.testing.assert_allclose(r.get(), ref.grad_adjoint(qf), atol=_tol(dev))
    # dot test <D x, q> == <x, D^T q> on the reference
    x = RNG.standard_normal((C, H, W))
    assert np.vdot(ref.grad(x), qf) == pytest.approx(np.vdot(x, ref.grad_adjoint(qf)), rel=1e-12)


@pytest.mark.oclgrind
def test_fourier_kernels(dev):
    n = 37
    rdt, cdt = dev.real_dtype, dev.complex_dtype
    ktb, R, S, otf = (RNG.standard_normal((4, n)) + 1j * RNG.standard_normal((4, n)))
    den = RNG.random(n) + 0.5
    rho, rho_v = 3.0, 2.0
    q = dev.queue
    Rd = cla.to_device(q, R.astype(cdt))
    k = KernelFile(dev, "solver.cl")
    k.get("admm_fourier")((n,), None, cla.to_device(q, ktb.astype(cdt)), cla.to_device(q, den.astype(rdt)), Rd, rho)
    np.testing.assert_allclose(Rd.get(), (ktb + rho * R) / den, atol=_tol(dev))
    Rd, Sd = cla.to_device(q, R.astype(cdt)), cla.to_device(q, S.astype(cdt))
    k.get("admm_fourier_unknown")((n,), None, cla.to_device(q, otf.astype(cdt)), cla.to_device(q, den.astype(rdt)), Rd, Sd,
                                  rho, rho_v)
    X = (rho_v * np.conj(otf) * S + rho * R) / den
    np.testing.assert_allclose(Rd.get(), X, atol=_tol(dev))
    np.testing.assert_allclose(Sd.get(), otf * X, atol=_tol(dev))


def _problem(C=3, H=40, W=52, r=3):
    b = RNG.random((C, H, W))
    pp = prepare(b, np.stack([_disk(r)] * C), unknown=True)
    return pp.b, pp.otf, pp.mask, pp.observed


@pytest.mark.oclgrind
@pytest.mark.parametrize("boundary", ["mirror", "unknown"])
@pytest.mark.parametrize("reference", ["all", "g", "refresh"])
def test_whole_solve_matches_reference(dev, boundary, reference):
    from focalsweep.solve.api import reference_table

    if reference == "refresh" and dev.info.is_simulator:
        pytest.skip("refresh passes admm_shrink another buffer of 'all''s compiled variant (NREF 2): the simulator "
                    "checks that variant there (CI's time)")
    bp, otf, mask, obs = _problem()
    refs, refresh = reference_table(3, reference)
    kw = dict(mask=mask, observed=obs, rho_v=300.0) if boundary == "unknown" else {}
    a, rho = 8000.0, 8000.0 / 30
    # Oclgrind checks every access of every iteration alike: 3 + 3 there (the first iteration from the
    # initial state and two from a previous one run every kernel and branch; CI's time), 15 + 15 elsewhere
    n = 3 if "oclgrind" in dev.info.platform_name.lower() else 15
    r4 = ref.admm(bp, otf, np.full((3, 1), -1), alpha=a, beta=1, gamma=0, rho=rho, iterations=n, **kw)
    r5 = ref.admm(bp, otf, refs, alpha=a, beta=1, gamma=0.75, rho=rho, iterations=n, ref_images=r4, init=r4,
                  refresh=refresh, **kw)
    eng = ADMMEngine(dev, fft.get_backend(dev, "host"), bp, refs, mask=mask if boundary == "unknown" else None)
    eng.configure(otf, alpha=a, rho=rho, use_refs=False, rho_v=300.0)
    eng.run(n, beta=1, gamma=0, rho=rho)
    np.testing.assert_allclose(eng.result(), r4, atol=_tol(dev, 1e-11, 3e-5))
    eng.snapshot_reference()
    eng.configure(otf, alpha=a, rho=rho, use_refs=True, refresh=refresh, rho_v=300.0)
    eng.run(n, beta=1, gamma=0.75, rho=rho)
    np.testing.assert_allclose(eng.result(), r5, atol=_tol(dev, 1e-11, 1e-4))


@pytest.mark.slow
@pytest.mark.oclgrind_memory
def test_every_fft_backend_gives_the_same_solve(device):
    bp, otf, mask, obs = _problem(C=2, H=24, W=30)
    refs = np.array([[1], [0]])
    outs = {}
    for name, why in fft.available_backends(device).items():
        if why:
            continue
        eng = ADMMEngine(device, fft.get_backend(device, name), bp, refs, mask=mask)
        eng.configure(otf, alpha=8000, rho=267, use_refs=True)
        eng.run(3 if "oclgrind" in device.info.platform_name.lower() else 10, beta=1, gamma=0.5, rho=267)  # CI's time
        outs[name] = eng.result()
    base = outs.pop("host")
    for name, o in outs.items():
        np.testing.assert_allclose(o, base, atol=1e-4, err_msg=name)


@pytest.mark.oclgrind
def test_set_zero_and_copy_real_kernels(dev):
    """The buffer kernels the engine zeroes and copies with (instead of a fill or buffer copy,
    which Oclgrind does not count as initialization): exact at both precisions."""
    rdt = dev.real_dtype
    x = cla.to_device(dev.queue, RNG.standard_normal(37).astype(rdt))
    y = cla.to_device(dev.queue, RNG.standard_normal(37).astype(rdt))
    KernelFile(dev, "solver.cl").get("copy_real")((37,), None, x, y)
    np.testing.assert_array_equal(y.get(), x.get())
    KernelFile(dev, "solver.cl").get("set_zero")((37,), None, x)
    np.testing.assert_array_equal(x.get(), np.zeros(37, rdt))


@pytest.mark.oclgrind
def test_preparation_kernels(dev):
    """The per-image preparation kernels (mask_data, taper_blend, otf_apply, scale_real) against
    float64 numpy on odd sizes."""
    C, H, W = 3, 7, 11
    rdt, cdt, q = dev.real_dtype, dev.complex_dtype, dev.queue
    k = KernelFile(dev, "solver.cl")
    b, y = RNG.standard_normal((2, C, H, W))
    m = (RNG.random((H, W)) > 0.4).astype(float)
    w = RNG.random((H, W))
    bd, yd, wb = (cla.to_device(q, a.astype(rdt)) for a in (b, y, np.zeros_like(b)))
    k.get("mask_data")((H * W, C), None, cla.to_device(q, m.astype(rdt)), bd, wb)
    np.testing.assert_allclose(wb.get(), m * b, atol=_tol(dev))
    k.get("taper_blend")((H * W, C), None, bd, yd, cla.to_device(q, w.astype(rdt)))
    np.testing.assert_allclose(bd.get(), w * b + (1 - w) * y, atol=_tol(dev))
    otf, X = RNG.standard_normal((2, C, H, 6)) + 1j * RNG.standard_normal((2, C, H, 6))
    for conj in (0, 1):
        Xd = cla.to_device(q, X.astype(cdt))
        k.get("otf_apply")((X.size,), None, cla.to_device(q, otf.astype(cdt)), Xd, conj)
        np.testing.assert_allclose(Xd.get(), (np.conj(otf) if conj else otf) * X, atol=_tol(dev, f32=1e-5))
    Xd = cla.to_device(q, X.astype(cdt))
    with pytest.raises(TypeError, match="argument x holds complex.* the kernel reads float"):
        k.get("scale_real")((2 * X.size,), None, Xd, 2.5)  # a typed array of the wrong element type: refused
    k.get("scale_real")((2 * X.size,), None, Xd.data, 2.5)  # its bare buffer: complex scaled as 2 reals, knowingly
    np.testing.assert_allclose(Xd.get(), 2.5 * X, atol=_tol(dev, f32=1e-5))


@pytest.mark.oclgrind
@pytest.mark.parametrize("boundary", ["mirror", "unknown"])
def test_whole_solve_prepared_on_the_device_matches_the_host_preparation(dev, boundary):
    """ADMMEngine.load with taper weights (what Solver does per image) gives the host float64
    preparation: the edge taper of boundary.pad_image, the data on the observed pixels, K x and
    conj(K) B; and the solve from it matches a solve from the host-prepared data."""
    from focalsweep.solve.boundary import grid_for

    C = 3
    b = RNG.random((C, 14, 19))  # small: this runs under Oclgrind's every check in CI
    g = grid_for(b.shape[-2:], np.stack([_disk(2)] * C), unknown=boundary == "unknown")
    tapered, observed = g.pad(b)  # host, float64
    refs = np.array([[1], [2], [0]])
    host = ADMMEngine(dev, fft.get_backend(dev, "host"), tapered, refs, mask=g.mask)
    ours = ADMMEngine(dev, fft.get_backend(dev, "host"), g.mirror(b, dev.real_dtype), refs, mask=g.mask, otf=g.otf,
                      taper=g.weights)
    tol = _tol(dev, 1e-12, 2e-6)
    for eng in (host, ours):
        eng.configure(g.otf, alpha=8000.0, rho=267.0, use_refs=False, rho_v=300.0)
    np.testing.assert_allclose(ours.img.get(), tapered, atol=tol)
    if boundary == "unknown":
        kx = np.fft.irfft2(g.otf * np.fft.rfft2(tapered), s=tapered.shape[-2:])
        np.testing.assert_allclose(ours.wb.get(), observed, atol=tol)
        np.testing.assert_allclose(ours.kx.get(), kx, atol=tol)
    else:
        ktb = 8000.0 * np.conj(g.otf) * np.fft.rfft2(tapered)
        np.testing.assert_allclose(ours.ktb.get(), ktb, rtol=tol, atol=tol * np.abs(ktb).max())
    for eng in (host, ours):
        eng.run(5, beta=1, gamma=0, rho=267.0)
    np.testing.assert_allclose(ours.result(), host.result(), atol=_tol(dev, 1e-11, 2e-5))
