"""``focalsweep capture sweep`` and ``focalsweep capture psf``: the bench side of the command line.

``--stage sim`` serves an in-process simulated stage on a pty (homed, with a position trigger the
simulated camera follows); any other value is a pyserial URL (a port, a pty path, socket://,
spy://...). ``--camera``: ``sim[:SCENE]`` (a point source by default), ``aravis:NAME``,
``files:DIR``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from ..capture.rig import Rig, capture_frames
from ..choices import Gating
from ..errors import ConfigError
from ..renames import old_option

capture_app = typer.Typer(help="Sweep captures and PSF calibration on a stage and a camera.", no_args_is_help=True)
console = Console()


StageOpt = typer.Option(..., "--stage", help="Stage port / pyserial URL, or 'sim' for an in-process simulated stage.")
StageDeviceOpt = typer.Option(1, "--stage-device", min=1, max=99, help="The stage's device number in the Zaber chain.")
StageAxisOpt = typer.Option(1, "--stage-axis", min=1, max=9, help="The stage's axis on that device.")
MicrostepOpt = typer.Option(None, "--microstep-um", help="The stage's microstep size in um at the resolution it reports "
                            "(default: from its device.id / peripheral.id and resolution, for the models focalsweep knows).")
JSONOpt = typer.Option(False, "--json", help="Print a JSON summary on stdout (the rest goes to stderr).")
OldSweepOpt = old_option("--sweep-mm", "--sweep-length-mm", "the sensor's travel during the exposure, mm")
CameraOpt = typer.Option("sim", "--camera", help="sim[:SCENE] (point source by default), aravis:NAME or files:DIR.")


def _run_frames(rig, *, out: Path, sweep_length_mm, exposure_ms, frames, gating, jitter_ms, home, prefix, extra):
    from ..capture.runner import SweepSettings, check_sweep_plan, home_if_needed, run_sweep
    from ..capture.store import CaptureStore

    home_if_needed(rig.stage, home)
    settings = SweepSettings(sweep_length_mm=sweep_length_mm, exposure_ms=exposure_ms, start_mm=rig.start_mm, gating=gating,
                             jitter_bound_ms=jitter_ms)
    check_sweep_plan(rig.stage, settings)  # refused here, the run folder holds nothing yet
    store = CaptureStore(out, run_info={
        "stage": rig.stage.url, "device_id": rig.stage.device_id, "stage_identity": rig.stage.identity,
        "camera": rig.camera.describe(), "kind": prefix})
    entries = []
    try:
        for k in range(frames):
            with console.status(f"{prefix} {k + 1} of {frames}: approach, swept exposure, frame"):
                e = run_sweep(rig.stage, rig.camera, settings, store, name=store.next_name(prefix), extra_meta=extra)
            entries.append(e)
            m = json.loads((out / e["manifest"]).read_text())
            log = m["sweep_log"]
            a = log.get("achieved", {})
            jit = log.get("software_jitter_ms")
            console.print(
                f"{e['name']}: {'[green]valid[/green]' if e['valid'] else '[red]invalid[/red] ' + '; '.join(e['reasons'])} — "
                f"gating {log['gating']}, {log.get('polls_count', 0)} polls, speed {a.get('speed_mm_s') or float('nan'):.4f} mm/s "
                f"({(a.get('speed_error') or 0):+.2%}), non-uniformity {(a.get('nonuniformity') or 0):.2%}"
                + (f", software jitter {jit:+.2f} ms" if jit is not None else ""))
    except BaseException as exc:
        if store.run["status"] == "running":
            store.finish("aborted", f"{type(exc).__name__}: {exc}")
        raise
    store.finish("complete")
    return store, entries


@capture_app.command("sweep")
def sweep(
    stage: str = StageOpt,
    camera: str = CameraOpt,
    sweep_length_mm: float = typer.Option(0.5, "--sweep-length-mm", help="Sensor travel during the exposure (mm)."),
    _old: Optional[str] = OldSweepOpt,
    exposure_ms: float = typer.Option(500.0, "--exposure-ms", help="Exposure time; the sweep runs at constant speed inside it."),
    out: Path = typer.Option(..., "--out", help="New folder for the frames and manifests."),
    frames: int = typer.Option(1, "--sweeps", help="Sweeps to capture (one frame each)."),
    _old_frames: Optional[str] = old_option("--frames", "--sweeps", "sweeps to capture, one frame each"),
    start_mm: Optional[float] = typer.Option(None, "--start-mm",
                                             help="Stage position where the exposure opens (default: the current one)."),
    gating: Gating = typer.Option("auto", "--gating", help="auto, trigger (the stage's position trigger) or software."),
    jitter_ms: float = typer.Option(5.0, "--jitter-bound-ms", help="Software gating: largest accepted trigger jitter."),
    home: bool = typer.Option(False, "--home", help="Home the stage first if it is not homed."),
    lens: str = typer.Option("tri-focal", "--lens", help="Simulated camera: the lens design."),
    depth_m: float = typer.Option(2.0, "--depth-m", help="Simulated camera: the scene (or point source) distance."),
    sensor_mm: float = typer.Option(50.75, "--sensor-mm", help="Simulated camera: sensor distance at the sweep start."),
    tilt_deg: float = typer.Option(0.0, "--tilt-deg", help="Simulated camera: stage axis tilt against the optical axis."),
    scene_rows: int = typer.Option(96, "--scene-rows", help="Simulated camera: scene rows."),
    timeout_s: float = typer.Option(0.5, "--timeout-s", help="Stage reply timeout."),
    checksums: bool = typer.Option(False, "--checksums", help="Use Zaber checksums."),
    stage_device: int = StageDeviceOpt,
    stage_axis: int = StageAxisOpt,
    microstep_um: Optional[float] = MicrostepOpt,
    as_json: bool = JSONOpt,
):
    """Swept exposures: constant speed inside the exposure, logged, stored atomically with a manifest.

    Exit code 0: every frame valid; 2: bad input (nothing moved); 3: some frames invalid (kept and
    marked so in their manifests, with the reasons)."""
    if frames < 1:
        raise ConfigError(f"--sweeps {frames}: capture at least 1 sweep (nothing moved).")
    if not (math.isfinite(jitter_ms) and jitter_ms > 0):
        raise ConfigError(f"--jitter-bound-ms {jitter_ms}: the largest accepted trigger jitter is a time > 0 ms "
                          "(e.g. 5; nothing moved).")
    check_new_run_folder(out, "--out")
    from ..summary import json_summary

    with json_summary(as_json, console) as summary:
        rig = Rig(stage, camera, lens=lens, depth_m=depth_m, sensor_mm=sensor_mm, tilt_deg=tilt_deg, start_mm=start_mm,
                  timeout_s=timeout_s, checksums=checksums, scene_rows=scene_rows, window_px=32, seed=0,
                  stage_address=(stage_device, stage_axis), microstep_um=microstep_um)
        try:
            console.print(f"stage {rig.stage.url} ({rig.stage.model}, device.id {rig.stage.device_id}, microstep "
                          f"{rig.stage.step_mm * 1e3:g} um from {rig.stage.microstep_source}, range "
                          f"{rig.stage.limit_min_mm:.3f}-{rig.stage.limit_max_mm:.3f} mm); camera {rig.camera.name}")
            camera_info = rig.camera.describe()
            store, entries = _run_frames(rig, out=out, sweep_length_mm=sweep_length_mm, exposure_ms=exposure_ms, frames=frames,
                                         gating=gating, jitter_ms=jitter_ms, home=home, prefix="sweep", extra={"depth_m": depth_m})
        finally:
            rig.close()
        bad = [e for e in entries if not e["valid"]]
        console.print(f"wrote {len(entries)} frame(s) and {store.path}" + (f"; {len(bad)} invalid" if bad else ""))
        summary.update(out=str(out), manifest=str(store.path), stage=rig.stage.identity, camera=camera_info,
                       frames=[{k: e.get(k) for k in ("name", "valid", "reasons", "image", "manifest", "polls")} for e in entries],
                       invalid=len(bad))
        if bad:  # a run whose frames are invalid is not a success (each was said above; the files are kept)
            raise typer.Exit(code=3)


PITCH_UM_OPT = typer.Option(None, "--pitch-um", help="The camera's pixel pitch in um (default: what the "
                            "frames record, e.g. the simulated camera's; the table's x / y axes use it).")
START_MM_OPT = typer.Option(None, "--start-mm",
                            help="Capture now: stage position where the exposure opens (default: the current one).")


@capture_app.command("psf")
def psf(
    out: Path = typer.Option(..., "--out", help="Output PSF table (.h5), the format of `focalsweep psf`."),
    from_dirs: list[Path] = typer.Option([], "--from", help="Folders of point-source captures (one per depth; repeatable)."),
    depth_m: list[float] = typer.Option([], "--depth-m", help="Point-source distance per --from folder (or for a new capture)."),
    dark: Optional[Path] = typer.Option(None, "--dark", help="Folder of dark frames (source off) for background and hot pixels."),
    dark_frames: int = typer.Option(2, "--dark-frames", help="Capture now with a simulated camera: dark frames to take (source off)."),
    window_px: int = typer.Option(64, "--window", help="PSF window in pixels."),
    pitch_um: Optional[float] = PITCH_UM_OPT,
    stage: Optional[str] = typer.Option(None, "--stage", help="Capture now: stage port / URL or 'sim'."),
    camera: str = CameraOpt,
    frames: int = typer.Option(3, "--average", help="Capture now: sweeps to average into the PSF."),
    _old_frames: Optional[str] = old_option("--frames", "--average", "capture now: sweeps to average into the PSF"),
    sweep_length_mm: float = typer.Option(0.5, "--sweep-length-mm", help="Capture now: sensor travel during the exposure (mm)."),
    _old: Optional[str] = OldSweepOpt,
    exposure_ms: float = typer.Option(500.0, "--exposure-ms", help="Exposure time; the sweep runs at constant speed inside it."),
    captures: Optional[Path] = typer.Option(None, "--captures", help="Capture now: folder for the frames (default: next to --out)."),
    home: bool = typer.Option(False, "--home", help="Capture now: home the stage first if it is not homed."),
    lens: str = typer.Option("tri-focal", "--lens", help="Simulated camera: the lens design."),
    sensor_mm: float = typer.Option(50.75, "--sensor-mm", help="Simulated camera: sensor distance at the sweep start (mm)."),
    start_mm: Optional[float] = START_MM_OPT,
    gating: Gating = typer.Option("auto", "--gating", help="Capture now: auto, trigger or software (as capture sweep)."),
    stage_device: int = StageDeviceOpt,
    stage_axis: int = StageAxisOpt,
    microstep_um: Optional[float] = MicrostepOpt,
    as_json: bool = JSONOpt,
):
    """A measured PSF table from a white point source: background, hot pixels, centroid, crop, normalize."""
    from ..psf.table import check_depth
    from ..psf.tablefile import check_table_target, write_table
    from ..summary import json_summary

    if out.suffix.lower() not in (".h5", ".hdf5"):
        raise ConfigError(f"--out {out}: a PSF table is an HDF5 file (.h5).")
    check_table_target(out)
    with json_summary(as_json, console) as summary:
        depth_m = [check_depth(z, "--depth-m") for z in depth_m]
        if len(set(depth_m)) != len(depth_m):
            raise ConfigError(f"--depth-m lists a distance twice ({depth_m}); give one distance per --from folder.")
        dirs, user_dark = list(from_dirs), dark
        if not (isinstance(window_px, int) and window_px >= 4):
            raise ConfigError(f"--window {window_px}: the PSF window is a whole number of pixels, at least 4.")
        if pitch_um is not None and not (math.isfinite(pitch_um) and pitch_um > 0):
            raise ConfigError(f"--pitch-um must be finite and > 0, got {pitch_um}.")
        if stage:
            if len(depth_m) != 1:
                raise ConfigError("capturing a PSF needs exactly one --depth-m (the point source distance).")
            if frames < 1 or dark_frames < 0:
                raise ConfigError(f"--average {frames} / --dark-frames {dark_frames}: average at least 1 sweep; "
                                  "take 0 or more dark frames.")
            cap = captures or out.with_name(out.stem + "-frames")
            check_new_run_folder(cap, "--captures")  # before the stage or camera starts
            rig = Rig(stage, camera if camera != "sim" else "sim:point", lens=lens, depth_m=depth_m[0], sensor_mm=sensor_mm,
                      tilt_deg=0.0, start_mm=start_mm, timeout_s=0.5, checksums=False, scene_rows=96, window_px=window_px, seed=0,
                      stage_address=(stage_device, stage_axis), microstep_um=microstep_um)
            sweep_kw = dict(sweep_length_mm=sweep_length_mm, exposure_ms=exposure_ms, gating=gating, jitter_ms=5.0, home=home)
            dark = _capture_point_source(rig, cap, depth_m[0], frames, dark, dark_frames, sweep_kw, window_px)
            dirs = [cap]
        if not dirs:
            raise ConfigError("give --from FOLDER (point-source captures) or --stage/--camera to capture them now.")
        if len(depth_m) != len(dirs):
            raise ConfigError(f"{len(dirs)} capture folder(s) but {len(depth_m)} --depth-m value(s); give one depth per folder.")
        try:
            labels = ("the point-source frames just captured in" if stage else "--from",
                      "the dark frames just captured in" if stage and user_dark is None else "--dark")
            table, infos = _measured_table(dirs, depth_m, dark, window_px, pitch_um, labels)
        except ConfigError as exc:
            if not stage:
                raise
            raise _refused_after_capture(exc, dirs[0], depth_m[0], out, dark) from None
        write_table(out, table)
        console.print(f"wrote {out}: psf{list(table.psf.shape)} (measured)")
        summary.update(out=str(out), shape=list(table.psf.shape), channels=table.channels, depths_m=list(table.depth_m),
                       pitch_um=table.attrs.get("pitch_um"), sources=[str(d) for d in dirs], calibration=infos)


def _refused_after_capture(exc: ConfigError, cap: Path, depth_m: float, out: Path, dark) -> ConfigError:
    """The refusal of frames just captured, saying what became of them and what to run next."""
    from ..capture.store import read_run

    try:
        valid = any(e.get("valid") for e in read_run(cap).get("frames", []))
    except ConfigError:
        valid = False
    if not valid:  # nothing to calibrate again: the run's manifest says why
        return ConfigError(f"{exc} No valid frame was captured (the reasons are in {cap / 'manifest.json'}); fix the "
                           "cause and capture again into another --captures folder.")
    again = f"focalsweep capture psf --from {cap} --depth-m {depth_m:g} --out {out}" + (f" --dark {dark}" if dark else "")
    return ConfigError(f"{exc} The frames just captured are kept in {cap}; once the cause is fixed, calibrate them "
                       f"without capturing again: {again} (with the corrected options), or capture anew into another "
                       "--captures folder.")


def check_new_run_folder(folder: Path, what: str) -> None:
    """Before the stage moves: *folder* is, or can become, a new (or empty) folder for a capture run;
    a run's folder or a folder holding anything else is refused, unchanged."""
    from ..paths import check_output_dir

    check_output_dir(folder, what)
    if (folder / "manifest.json").exists():
        raise ConfigError(f"{what} {folder} already holds a capture run (manifest.json); choose a new {what} folder "
                          "(nothing there was changed).")
    if folder.is_dir() and any(folder.iterdir()):
        raise ConfigError(f"{what} {folder} holds files of its own; a capture run writes into a new (or empty) "
                          f"{what} folder (nothing there was changed).")


def _capture_point_source(rig, cap: Path, depth_m: float, frames: int, dark, dark_frames: int, sweep_kw: dict,
                          window_px: int):
    """Swept frames of the point source into *cap*, then (a simulated source, no --dark) dark frames
    with the source off; the dark folder to use (None: none)."""
    try:
        shape = getattr(rig.camera, "shape", None)  # a camera that knows its frame size: the window is checked first
        if shape is not None and window_px > min(shape):
            raise ConfigError(f"--window {window_px} does not fit the camera's {shape[0]} x {shape[1]} frames; "
                              f"use 4-{min(shape)} px (nothing was captured).")
        _run_frames(rig, out=cap, frames=frames, prefix="psf", extra={"depth_m": depth_m, "point_source": True}, **sweep_kw)
        if dark is None and hasattr(rig.camera, "light") and dark_frames > 0:
            rig.camera.light = False  # the simulated source off: dark frames with the same sweep
            dark = cap / "dark"
            _run_frames(rig, out=dark, frames=dark_frames, prefix="dark", extra={"depth_m": depth_m, "point_source": False},
                        **sweep_kw)
        elif dark is None:
            console.print("[yellow]note:[/yellow] no --dark frames: background from the frame border, hot pixels "
                          "as isolated outliers (dark frames with the source off are more reliable).")
    finally:
        rig.close()
    return dark


def _measured_table(dirs, depth_m, dark, window_px: int, pitch_um, labels=("--from", "--dark")):
    """The table of the point-source folders (one per depth) and each folder's calibration record
    (*labels*: how a refusal names the point-source and the dark folders)."""
    from ..capture.calibrate import measure_psf, table_from_measurements
    from ..capture.store import read_run

    darks = capture_frames(dark, labels[1]) if dark else None
    psfs, infos, channels, pitches = [], [], None, set()
    for d, z in zip(dirs, depth_m):
        fr = capture_frames(d, labels[0])
        pitches |= {float(m["pixel_pitch_um"]) for _, m in fr if m.get("pixel_pitch_um")}
        p, info = measure_psf(fr, darks, window_px=window_px)
        ch = "rgb" if info["cfa"] else "g"
        if channels not in (None, ch):
            raise ConfigError("the capture folders mix colour and mono frames.")
        channels = ch
        psfs.append(p)
        infos.append(info)
        try:
            info["run_status"] = read_run(d).get("status")
        except ConfigError:
            pass
        console.print(f"{d} @ {z:g} m: {info['frames']} frame(s), background {info['background']}, {info['hot_pixels']} hot "
                      f"pixel(s), centroid ({info['centroid_px'][0]:.2f}, {info['centroid_px'][1]:.2f}), peak SNR "
                      f"{info['peak_snr']:.0f}" + (f" [yellow]{info['warning']}[/yellow]" if "warning" in info else ""))
    if pitch_um is None and len(pitches) > 1:
        raise ConfigError(f"the frames record different pixel pitches ({sorted(pitches)} um); give --pitch-um.")
    pitch = pitch_um if pitch_um is not None else (pitches.pop() if pitches else None)
    if pitch is not None and not (math.isfinite(pitch) and pitch > 0):
        raise ConfigError(f"--pitch-um must be finite and > 0, got {pitch}.")
    if pitch is None:
        console.print("[yellow]note:[/yellow] the frames record no pixel pitch: the table's x / y axes are in pixels; "
                      "pass --pitch-um to record it.")
    table = table_from_measurements(psfs, list(depth_m), infos, channels or "g", [str(d) for d in dirs], pitch_um=pitch)
    return table, infos

