"""Sweep capture end to end over a real pty link: runner, log, cameras, atomic store, faults,
PSF calibration into a table that `focalsweep reconstruct` accepts."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from conftest import assert_sweep_ran, require_or_skip, sweep_until_valid

from focalsweep.capture.camera import CameraError, FileCamera, cfa_of_pixel_format, read_frame_file
from focalsweep.capture.runner import SweepAborted, SweepSettings, analyse_window, run_sweep
from focalsweep.capture.servers import PtyServer, TcpServer
from focalsweep.capture.simulator import Faults, StageModel, ZaberSimulator
from focalsweep.capture.stage import StageDisconnected, StageNotHomed, ZaberStage
from focalsweep.capture.store import CaptureStore, read_run
from focalsweep.capture.zaber import StageError
from focalsweep.errors import ConfigError

START = 10.0


def manifest(store, entry):
    from focalsweep.capture.store import read_frame_manifest

    return read_frame_manifest(store.folder / entry["manifest"])


# -- end to end -------------------------------------------------------------------------------------
@pytest.mark.parametrize("gating", ["trigger", "software"])
def test_sweep_end_to_end_against_the_simulator(tmp_path, gating, stage_rig, sim_camera):
    def sweep(attempt):
        nonlocal sim, st, store
        sim, st = stage_rig()
        cam = sim_camera(sim if gating == "trigger" else None)
        store = CaptureStore(tmp_path / f"run{attempt}")
        return run_sweep(st, cam, SweepSettings(start_mm=START, gating=gating), store)

    sim = st = store = None
    e = sweep_until_valid(sweep)
    assert e["valid"], e["reasons"]
    m = manifest(store, e)
    log = m["sweep_log"]
    assert log["gating"] == gating
    p = log["polls"][10]
    assert set(p) >= {"t", "rtt_ms", "pos", "pos_mm", "status", "warning"}
    assert log["commanded"]["velocity_mm_s"] == pytest.approx(1.0)  # 0.5 mm in 500 ms
    a = log["achieved"]
    assert abs(a["speed_error"]) < 0.01 and a["nonuniformity"] < 0.03 and abs(a["travel_error"]) < 0.02
    assert m["frame_id"] == 1 and "timestamp_s" in m and m["cfa"] == "RGGB"
    if gating == "software":
        assert abs(log["software_jitter_ms"]) < 5.0
    else:
        assert abs(log["trigger_vs_log_ms"]) < 5.0  # the trigger edge agrees with the logged trajectory
        assert len(sim.trigger_edges) == 1 and sim.trigger_edges[0][1] == pytest.approx(START / st.step_mm, abs=2)
    # the camera followed the logged trajectory: sensor 50.75 -> 51.25 mm during the exposure
    d = m["sensor_mm_sampled"]
    assert d[0] == pytest.approx(50.75 + 0.5 / 18, abs=0.01) and d[-1] == pytest.approx(51.25 - 0.5 / 18, abs=0.01)
    img, meta = read_frame_file(store.folder / e["image"])
    assert img.dtype == np.uint16 and img.shape == (96, 128)
    assert read_run(store.folder)["status"] == "running" and read_run(store.folder)["frames"][0]["valid"]
    store.finish("complete")
    assert read_run(store.folder)["status"] == "complete"


def test_software_jitter_is_bounded(tmp_path, stage_rig, sim_camera):
    sim, st = stage_rig()
    store = CaptureStore(tmp_path / "run")
    e = run_sweep(st, sim_camera(), SweepSettings(start_mm=START, gating="software", jitter_bound_ms=1e-4), store)
    assert not e["valid"] and any("jitter" in r for r in e["reasons"])
    assert manifest(store, e)["valid"] is False


def test_tilted_axis_shifts_the_image_laterally(tmp_path, stage_rig, sim_camera):
    """tan(5 deg) x the mean travel (0.25 mm) / 6.45 um = 3.4 px along x (an ideal lens, whose
    compact PSF stays inside the window)."""
    from focalsweep.psf.optic import IdealLens

    def centroid_x(tilt):
        sim, st = stage_rig()
        store = CaptureStore(tmp_path / f"t{tilt}")
        e = run_sweep(st, sim_camera(sim, optic=IdealLens(50.0, 8.0), tilt_deg=tilt, read_noise=0.0,
                                          hot_pixels=0, window_px=48),
                      SweepSettings(start_mm=START), store)
        img = read_frame_file(store.folder / e["image"])[0].astype(float) - 64
        img = np.clip(img, 0, None)
        return (img * np.arange(img.shape[1])).sum() / img.sum()

    shift = centroid_x(5.0) - centroid_x(0.0)
    assert shift == pytest.approx(math.tan(math.radians(5.0)) * 0.25 / 6.45e-3, abs=0.5)


def test_checksums_and_socket_and_spy_transports(tmp_path, sim_camera):
    def sweep(attempt):
        srv = TcpServer(ZaberSimulator(StageModel(homed=True), checksums=True))
        try:
            st = ZaberStage(srv.url, timeout_s=0.5, checksums=True)
            e = run_sweep(st, sim_camera(), SweepSettings(start_mm=START, gating="software"),
                          CaptureStore(tmp_path / f"sock{attempt}"))
            st.close()
        finally:
            srv.close()
        return e

    e = sweep_until_valid(sweep)
    assert e["valid"], e["reasons"]
    srv2 = PtyServer(ZaberSimulator(StageModel(homed=True)))
    try:
        log = tmp_path / "traffic.txt"
        st = ZaberStage(f"spy://{srv2.path}?file={log}", timeout_s=0.5)
        st.position_mm()
        st.close()
    finally:
        srv2.close()
    assert "get pos" in log.read_text()


# -- refusals and faults mid-sweep (over the pty) -------------------------------------------------------
def test_not_homed_refuses_to_sweep_and_nothing_moves(tmp_path, stage_rig, sim_camera):
    sim, st = stage_rig(homed=False)
    x0 = st.position_mm()
    with pytest.raises(StageNotHomed, match="not homed"):
        run_sweep(st, sim_camera(), SweepSettings(start_mm=START), CaptureStore(tmp_path / "run"))
    assert st.position_mm() == x0
    assert read_run(tmp_path / "run")["frames"] == []


@pytest.mark.parametrize("kind,flag", [("stall", "FS"), ("limit", "WL")])
def test_stall_or_limit_mid_sweep_aborts_marks_invalid_and_saves_the_log(tmp_path, kind, flag, stage_rig, sim_camera):
    # motion command 1 is the approach, 2 the sweep: the fault strikes 0.2 s into the sweep
    sim, st = stage_rig(Faults(mid_move=(2, 0.2, kind)))
    store = CaptureStore(tmp_path / "run")
    with pytest.raises(SweepAborted, match=flag) as exc:
        run_sweep(st, sim_camera(sim), SweepSettings(start_mm=START), store)
    entry = exc.value.entry
    m = manifest(store, entry)
    assert m["valid"] is False and m["aborted"] and flag in m["reasons"][0]
    polls = m["sweep_log"]["polls"]
    assert polls[-1]["warning"] == flag and len(polls) > 10
    run = read_run(store.folder)
    assert run["status"] == "aborted" and flag in run["reason"]
    # the flag stays until cleared: the next sweep is refused before anything moves
    sim2, st2 = stage_rig(Faults(mid_move=(2, 0.2, kind)))
    with pytest.raises(SweepAborted):
        run_sweep(st2, sim_camera(sim2), SweepSettings(start_mm=START), CaptureStore(tmp_path / "run2"))
    x = st2.position_mm()
    with pytest.raises(StageError, match="clear it"):
        run_sweep(st2, sim_camera(sim2), SweepSettings(start_mm=START), CaptureStore(tmp_path / "run3"))
    assert st2.position_mm() == x
    st2.command("warnings clear")
    assert st2.status().warning == "--"


def test_unplug_mid_sweep_saves_frame_and_partial_log(tmp_path, stage_rig, sim_camera):
    sim, st = stage_rig(Faults(mid_move=(2, 0.25, "unplug")))
    store = CaptureStore(tmp_path / "run")
    with pytest.raises(StageDisconnected, match="partial log"):
        run_sweep(st, sim_camera(sim), SweepSettings(start_mm=START), store)
    run = read_run(store.folder)
    assert run["status"] == "aborted" and "disconnected" in run["reason"]
    e = run["frames"][0]
    m = manifest(store, e)
    assert not e["valid"] and m["aborted"]
    assert 10 < len(m["sweep_log"]["polls"])  # the polls up to the unplug
    assert e["image"] and (store.folder / e["image"]).is_file()  # the exposure had started: its frame is kept


def test_existing_run_folder_is_refused_and_left_alone(tmp_path):
    store = CaptureStore(tmp_path / "run")
    before = (tmp_path / "run" / "manifest.json").read_bytes()
    with pytest.raises(ConfigError, match="already holds a capture run"):
        CaptureStore(tmp_path / "run")
    assert (tmp_path / "run" / "manifest.json").read_bytes() == before
    del store


CRASH = textwrap.dedent("""
    import os, sys
    import numpy as np
    from focalsweep.capture.store import CaptureStore
    store = CaptureStore(sys.argv[1])
    real = os.replace
    target = sys.argv[2]
    def dying_replace(src, dst):
        if str(dst).endswith(target):
            os._exit(3)  # the process dies between writing the temporary file and renaming it
        real(src, dst)
    os.replace = dying_replace
    store.add("frame_0000", np.full((8, 8), 7, np.uint16), {"cfa": "RGGB"}, valid=True, reasons=[])
""")


@pytest.mark.parametrize("dies_at", ["frame_0000.tif", "frame_0000.json"])
def test_a_crash_between_writes_leaves_only_complete_or_temporary_files(tmp_path, dies_at):
    folder = tmp_path / "run"
    r = subprocess.run([sys.executable, "-c", CRASH, str(folder), dies_at], capture_output=True, text=True)
    assert r.returncode == 3, r.stderr
    for f in folder.iterdir():
        if f.name.endswith(".tmp"):
            assert f.name.startswith(".")  # named as temporary
            continue
        if f.suffix == ".json":
            json.loads(f.read_text())  # complete
        if f.suffix == ".tif":
            img, _ = read_frame_file(f)
            assert img.shape == (8, 8) and (img == 7).all()
    names = {f.name for f in folder.iterdir() if not f.name.endswith(".tmp")}
    assert dies_at != "frame_0000.tif" or "frame_0000.tif" not in names
    assert "frame_0000.json" not in names or {"frame_0000.tif", "frame_0000.png"} <= names  # manifest after image
    assert read_run(folder)["frames"] == []  # the frame never completed


def test_frames_are_appended_and_a_torn_last_line_is_not_a_frame(tmp_path):
    """frames.jsonl grows by one line per frame (the manifest is not rewritten per frame); a line
    cut off by a crash mid-append is skipped and counted, the frames before it stay."""
    store = CaptureStore(tmp_path / "run")
    manifest_before = (tmp_path / "run" / "manifest.json").read_bytes()
    for k in range(3):
        store.add(store.next_name("f"), np.full((4, 4), k, np.uint16), {"cfa": "RGGB"}, valid=True, reasons=[])
    assert (tmp_path / "run" / "manifest.json").read_bytes() == manifest_before
    log = tmp_path / "run" / "frames.jsonl"
    assert len(log.read_text().splitlines()) == 3
    with open(log, "a") as fh:
        fh.write('{"name": "f_0003", "val')  # the process died here
    run = read_run(tmp_path / "run")
    assert [e["name"] for e in run["frames"]] == ["f_0000", "f_0001", "f_0002"] and run["torn_lines"] == 1


# -- cameras ------------------------------------------------------------------------------------------------
def test_genicam_bayer_names_and_a_red_frame_stays_red():
    from focalsweep.optics.sensor import demosaic_bilinear, mosaic

    assert [cfa_of_pixel_format(f) for f in ("BayerRG8", "BayerBG16", "BayerGR8", "BayerGB12", "Mono8")] == \
        ["RGGB", "BGGR", "GRBG", "GBRG", None]
    red = np.zeros((8, 8, 3))
    red[..., 0] = 1.0
    raw = mosaic(red, cfa_of_pixel_format("BayerRG8"))
    assert raw[0, 0] == 1.0 and raw[1, 1] == 0.0  # R at the first pixel, as GenICam defines BayerRG
    rgb = demosaic_bilinear(raw, "RGGB")
    assert rgb[..., 0].mean() > 0.9 and rgb[..., 2].mean() < 0.1


def test_files_camera_raw_with_sidecar_and_bad_files(tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    a = np.arange(12, dtype=np.uint16).reshape(3, 4)
    a.tofile(d / "a.raw")
    (d / "a.json").write_text(json.dumps({"width": 4, "height": 3, "dtype": "uint16", "cfa": "RGGB"}))
    np.save(d / "b.npy", a + 1)
    cam = FileCamera(d)
    cam.configure(500, "software")
    f1, f2 = cam.fetch({}), cam.fetch({})
    np.testing.assert_array_equal(f1.image, a)
    assert f1.meta["cfa"] == "RGGB"
    np.testing.assert_array_equal(f2.image, a + 1)
    with pytest.raises(CameraError, match="all 2 frames"):
        cam.fetch({})
    (d / "a.json").write_text(json.dumps({"width": 5, "height": 3, "dtype": "uint16"}))
    with pytest.raises(CameraError, match="truncated"):
        read_frame_file(d / "a.raw")
    with pytest.raises(CameraError, match="not a folder"):
        FileCamera(tmp_path / "nope")


def _aravis_or_skip():
    from focalsweep.capture.camera import list_aravis

    try:
        return list_aravis()
    except CameraError as exc:
        require_or_skip("aravis", str(exc))  # .ci/run's extras pass installs Aravis: required there


@pytest.mark.hardware
def test_sweep_with_the_aravis_fake_camera(tmp_path, stage_rig):
    from focalsweep.capture.camera import AravisCamera

    names = _aravis_or_skip()
    assert any("Fake" in n for n in names), names
    sim, st = stage_rig()
    cam = AravisCamera("Fake_1", "BayerRG8")
    store = CaptureStore(tmp_path / "run")
    e = run_sweep(st, cam, SweepSettings(start_mm=START, gating="software"), store)
    cam.close()
    m = manifest(store, e)
    assert e["image"] and m["camera"] == "aravis:Fake_1"
    assert m["pixel_format"] == "BayerRG8" and m["cfa"] == "RGGB"  # read back from the camera
    img, meta = read_frame_file(store.folder / e["image"])
    assert img.dtype == np.uint8 and img.shape == (m["height"], m["width"])
    assert m["exposure_ms"] == pytest.approx(500.0, rel=0.01)
    assert m["trigger"] == "software" and m["width"] > 0
    assert abs(m["sweep_log"]["achieved"]["speed_error"]) < 0.02


# -- analysis ------------------------------------------------------------------------------------------------
def test_window_analysis_on_a_synthetic_log():
    t = np.linspace(0, 1, 201)
    x = 5 + 0.5 * t + 0.002 * np.sin(2 * np.pi * 8 * t)
    polls = [{"t": a, "pos_mm": b} for a, b in zip(t, x)]
    a = analyse_window(polls, 0.1, 0.9, 0.5, 0.4)
    assert a["speed_mm_s"] == pytest.approx(0.5, rel=0.02) and 0.01 < a["nonuniformity"] < 0.2
    assert analyse_window(polls[:3], 0.1, 0.9, 0.5, 0.4)["speed_mm_s"] is None


def test_a_slow_poll_does_not_make_a_uniform_sweep_look_uneven():
    """A poll whose round trip took 25 ms (the host was busy) read its position up to 12.5 ms away
    from its logged midpoint, and no poll ran meanwhile. Unweighted, three such polls make a uniform
    1 mm/s sweep look uneven over 62 ms sub-windows by more than the 5 % bound (as on a loaded CI
    machine: 7-9 %); weighted by the round trip it stays under 1 %, and the crossing time and the
    travel skip them."""
    from focalsweep.capture.runner import time_at_position

    rng = np.random.default_rng(3)
    polls, ti = [], 0.0
    stalls = (0.2, 0.33, 0.47)
    while ti < 0.7:
        stall = next((s for s in stalls if 0 <= ti - s < 0.0025), None)
        rtt = 25e-3 if stall is not None else 0.5e-3
        read_at = ti + (0.0 if stall is not None else rng.uniform(-0.25e-3, 0.25e-3))
        t_mid = ti + 0.5 * rtt  # logged: the midpoint of the round trip; read at its start
        polls.append({"t": t_mid, "rtt_ms": rtt * 1e3, "pos_mm": 10.0 + 1.0 * (read_at - 0.1)})
        ti += rtt + 2e-3  # the next poll starts 2 ms after the reply
    unweighted = [dict(p, rtt_ms=0.5) for p in polls]
    a = analyse_window(polls, 0.1, 0.6, 1.0, 0.5)
    b = analyse_window(unweighted, 0.1, 0.6, 1.0, 0.5)
    assert b["nonuniformity"] > 0.05  # what the plain fit reported
    assert a["nonuniformity"] < 0.01 and abs(a["speed_error"]) < 0.002 and abs(a["travel_error"]) < 0.01
    assert a["slow_polls_in_window"] == 3
    assert time_at_position(polls, 10.0) == pytest.approx(0.1, abs=1e-3)


# -- PSF calibration ------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_capture_psf_makes_a_table_that_reconstruct_accepts(tmp_path):
    from typer.testing import CliRunner

    from focalsweep.cli import app
    from focalsweep.psf.tablefile import read_table

    run = CliRunner()
    r = run.invoke(app, ["capture", "psf", "--stage", "sim", "--camera", "sim", "--depth-m", "2", "--average", "2",
                         "--window", "24", "--out", str(tmp_path / "psf.h5")])
    assert r.exit_code == 0, r.output
    t = read_table(tmp_path / "psf.h5")
    assert t.psf.shape == (3, 1, 24, 24) and t.attrs["source"] == "measured"
    assert t.attrs["pitch_um"] == 6.45  # the pitch the (simulated) camera records, on the table's axes
    np.testing.assert_allclose(t.psf.sum(axis=(-2, -1)), 1.0)
    cal = t.attrs["calibration"][0]
    assert cal["hot_pixels"] == 5 and cal["background"] == "dark frames"
    r = run.invoke(app, ["capture", "sweep", "--stage", "sim", "--camera", "sim:skimage:astronaut", "--scene-rows", "48",
                         "--out", str(tmp_path / "caps")])
    assert_sweep_ran(r.exit_code, tmp_path / "caps", r.output)
    r = run.invoke(app, ["reconstruct", str(tmp_path / "caps"), "--psf", str(tmp_path / "psf.h5"), "--out", str(tmp_path / "rec"),
                         "--iterations-tv", "3", "--iterations-cross", "2"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "rec" / "sweep_0000-recon.tif").is_file()
    assert "sweep_0000.png" not in r.output  # the capture's preview is not taken for a capture


def _point_frames(cam, n: int) -> list:
    """n frames of the simulated camera's point source over a 1 mm sweep, as (image, meta)."""
    cam.configure(500, "software")
    polls = [{"t": 0.0, "pos_mm": START}, {"t": 1.0, "pos_mm": START + 1.0}]
    frames = []
    for _ in range(n):
        cam._trig = 0.25
        f = cam.fetch({"polls": polls})
        frames.append((np.array(f.image), f.meta))
    return frames


def test_measured_psf_matches_the_rendered_one_and_bad_frames_are_refused(sim_camera):
    from focalsweep.capture.calibrate import measure_psf

    cam = sim_camera(window_px=16, read_noise=1.0)
    frames = _point_frames(cam, 3)
    polls = [{"t": 0.0, "pos_mm": START}, {"t": 1.0, "pos_mm": START + 1.0}]
    cam.light = False
    darks = []
    for _ in range(2):
        cam._trig = 0.25
        f = cam.fetch({"polls": polls})
        darks.append((f.image, f.meta))
    psf, info = measure_psf(frames, darks, window_px=16)
    # reference: the camera's own noiseless PSF, through the same mosaic and bilinear demosaicing
    # (which a sharp PSF does not survive unchanged, in the calibration as in every capture)
    from focalsweep.optics.sensor import demosaic_bilinear, mosaic

    truth = sum(cam._psf(d) for d in frames[0][1]["sensor_mm_sampled"])
    H, W = cam.shape
    full = np.zeros((H, W, 3))
    full[H // 2 - 8:H // 2 + 8, W // 2 - 8:W // 2 + 8] = np.moveaxis(truth, 0, -1)
    ref = np.moveaxis(demosaic_bilinear(mosaic(full, "RGGB"), "RGGB")[H // 2 - 8:H // 2 + 8, W // 2 - 8:W // 2 + 8], -1, 0)
    ref = ref / ref.sum(axis=(-2, -1), keepdims=True)
    # green: 87 % of the light in the 16 px window; red and blue keep under 1 % of theirs there (the
    # tri-focal lens spreads them far wider: the camera renders that honestly), so their windows
    # hold little more than noise and only green is compared
    assert truth[1].sum() > 50 * max(truth[0].sum(), truth[2].sum())
    rel = np.linalg.norm(psf[1] - ref[1]) / np.linalg.norm(ref[1])
    assert rel < 0.1, rel  # noise, and the sub-pixel re-centring on the measured centroid
    assert np.hypot(info["centroid_px"][0] - H // 2, info["centroid_px"][1] - W // 2) < 0.5
    assert info["hot_pixels"] == 5
    with pytest.raises(ConfigError, match="no point source above the noise|only"):
        measure_psf(darks, None, window_px=16)
    sat = [(np.where(i > 1000, 4095, i).astype(np.uint16), m) for i, m in frames]
    with pytest.raises(ConfigError, match="saturates"):
        measure_psf(sat, darks, window_px=16)
    with pytest.raises(ConfigError, match="differ in size"):
        measure_psf(frames, [(np.zeros((4, 4), np.uint16), {})], window_px=16)


def test_the_simulated_camera_renders_every_order_that_lands_on_the_sensor(sim_camera):
    """The camera's kernels are the render's: its 16 px window plus every diffraction order's light
    beyond it out to the sensor's diagonal, so a frame holds what lands on the sensor (1 minus the
    light that misses it, to 1 point), not only the window (under 1 % of the tri-focal's red)."""
    from focalsweep.optics.designs import tri_focal
    from focalsweep.scene.kernels import sensor_share
    from focalsweep.scene.render import kernel_energy

    cam = sim_camera(window_px=16)
    core = cam._psf(50.75)
    k = cam._with_orders(core, 50.75, 51.25)
    share = [sensor_share(tri_focal(), (s.wavelengths_nm, s.weights), 2.0, (50.75, 51.25), pitch_um=6.45) for s in cam.spectra]
    np.testing.assert_allclose(kernel_energy(k), share, atol=0.01)
    assert core[0].sum() < 0.02 and kernel_energy(k)[0] > 0.9


def test_capture_cli_bad_input_is_refused_clearly(tmp_path):
    import subprocess as sp

    def run(*args):
        r = sp.run([sys.executable, "-m", "focalsweep", "capture", *args], capture_output=True, text=True, timeout=120)
        r.stderr = " ".join(r.stderr.split())  # rich wraps long lines
        return r

    r = run("sweep", "--stage", str(tmp_path / "no-such-port"), "--out", str(tmp_path / "a"))
    assert r.returncode == 2 and "cannot open" in r.stderr and "port name" in r.stderr
    r = run("sweep", "--stage", "sim", "--exposure-ms", "1", "--out", str(tmp_path / "b"))
    assert r.returncode == 2 and "lengthen the exposure" in r.stderr
    # a folder of frames made elsewhere, swept on the simulated stage: the file is the frame
    frames = tmp_path / "frames"
    frames.mkdir()
    np.save(frames / "f0.npy", np.full((6, 8), 100, np.uint16))
    r = run("sweep", "--stage", "sim", "--camera", f"files:{frames}", "--out", str(tmp_path / "c"), "--jitter-bound-ms", "50")
    assert_sweep_ran(r.returncode, tmp_path / "c", r.stdout + r.stderr)
    run_ = read_run(tmp_path / "c")
    assert run_["status"] == "complete" and len(run_["frames"]) == 1
    img, meta = read_frame_file(tmp_path / "c" / run_["frames"][0]["image"])
    assert (img == 100).all() and meta["sweep_log"]["gating"] == "software"
    before = sorted(p.name for p in (tmp_path / "c").iterdir())
    r = run("sweep", "--stage", "sim", "--camera", f"files:{frames}", "--out", str(tmp_path / "c"))
    assert r.returncode == 2 and "already holds a capture run" in r.stderr
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == before


def test_the_poll_log_is_its_own_csv_and_the_manifest_stays_small(tmp_path, stage_rig, sim_camera):
    import csv

    sim, st = stage_rig()
    store = CaptureStore(tmp_path / "run")
    e = run_sweep(st, sim_camera(sim), SweepSettings(start_mm=START, gating="trigger"), store)
    side = store.folder / e["manifest"]
    raw = json.loads(side.read_text())
    assert "polls" not in raw["sweep_log"] and raw["sweep_log"]["polls_file"] == "sweep_0000.polls.csv"
    with open(store.folder / "sweep_0000.polls.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == raw["sweep_log"]["polls_count"] > 50 and {"t", "pos_mm", "rtt_ms"} <= set(rows[0])
    assert side.stat().st_size < 8000  # was ~41 KB with the polls inline
    assert manifest(store, e)["sweep_log"]["polls"][3]["pos_mm"] == pytest.approx(float(rows[3]["pos_mm"]))


def test_without_darks_a_hot_pixel_does_not_outshine_the_source(sim_camera):
    """`capture psf --from DIR` without `--dark` once locked onto a hot pixel and reported "no
    point source" (with darks the peak SNR is 296): pixels far above every neighbour are set aside
    before the source is searched for."""
    from focalsweep.capture.calibrate import measure_psf

    cam = sim_camera(window_px=16, read_noise=1.0)
    frames = _point_frames(cam, 3)
    for img, _ in frames:
        img[5, 7] = np.iinfo(img.dtype).max if img.dtype.kind == "u" else 4095  # a hot pixel far from the source
    psf, info = measure_psf(frames, None, window_px=16)
    H, W = cam.shape
    assert np.hypot(info["centroid_px"][0] - H // 2, info["centroid_px"][1] - W // 2) < 1.0, info
    assert info["hot_pixels"] >= 1 and info["peak_snr"] > 20
