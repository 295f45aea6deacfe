"""Shared fixtures: an isolated cache folder and the default OpenCL device."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

# Keep the PoCL compile cache across runs (it is only a cache) but isolate focalsweep's own
# cache (FFT choices) so tests never read or write the user's.
if "POCL_CACHE_DIR" not in os.environ:
    _pocl = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "focalsweep" / "pocl"
    _pocl.mkdir(parents=True, exist_ok=True)
    os.environ["POCL_CACHE_DIR"] = str(_pocl)
os.environ["FOCALSWEEP_CACHE_DIR"] = tempfile.mkdtemp(prefix="focalsweep-test-cache-")
os.environ.setdefault("MPLBACKEND", "Agg")
# FOCALSWEEP_DEVICE is honoured (it picks the device of the `device` fixtures and of every solve and
# PSF that takes the default), so the kernel and end-to-end tests can run on each implementation:
#   FOCALSWEEP_DEVICE=Oclgrind python -m pytest tests/test_psf.py
for var in ("FOCALSWEEP_FFT", "FOCALSWEEP_PRECISION", "FOCALSWEEP_DISABLE_FP64", "FOCALSWEEP_KERNEL_DIR"):
    os.environ.pop(var, None)


@pytest.fixture(scope="session")
def device():
    from focalsweep.device import select_device

    return select_device()


@pytest.fixture(scope="session")
def device64():
    from focalsweep.device import select_device

    dev = select_device()
    if not dev.info.fp64:
        pytest.skip(f"{dev.info.label} has no cl_khr_fp64")
    return select_device(precision="float64")


class CliResult:
    """A command's outcome as `focalsweep` (cli.main) would end it: exit code and all it said."""

    def __init__(self, res):
        from focalsweep.errors import FocalSweepError

        self.exception = res.exception
        self.output = res.output
        self.code = res.exit_code
        self.traceback = False
        if res.exception is not None and not isinstance(res.exception, SystemExit):
            if isinstance(res.exception, FocalSweepError):
                self.code = 2
                self.output += f"\nerror: {res.exception}"
            else:
                self.code = 1
                self.traceback = True
                self.output += f"\n{type(res.exception).__name__}: {res.exception}"

    @property
    def flat(self) -> str:
        """The output with rich's line wrapping undone (long paths are wrapped at 80 columns)."""
        return self.output.replace("\n", "")

    @property
    def clear_error(self) -> bool:
        return self.code in (2, 3) and not self.traceback

    def __repr__(self):
        return f"<exit {self.code}: {self.output[-800:]!r}>"


@pytest.fixture
def cli():
    """Run the command line in-process: cli(["reconstruct", ...]) -> CliResult."""
    from typer.testing import CliRunner

    from focalsweep.cli import app

    runner = CliRunner()

    def run(args, expect=None, **kw):
        res = CliResult(runner.invoke(app, [str(a) for a in args], **kw))
        log = os.environ.get("FOCALSWEEP_CLI_LOG")  # one JSON line per case, for the bad-input tally
        if log:
            import json

            with open(log, "a") as fh:
                fh.write(json.dumps({"args": [str(a) for a in args][:2], "code": res.code, "traceback": res.traceback,
                                     "expect": expect}) + "\n")
        return res

    return run


@pytest.fixture
def stage_rig():
    """A factory: ``stage_rig(faults=None, homed=True, checksums=False, timeout_s=0.5)`` ->
    (simulator, stage) with the stage client connected over a pty to the Zaber simulator; every
    stage and server it opened is closed at teardown, whatever the test did."""
    from focalsweep.capture.simulator import Faults, PtyServer, StageModel, ZaberSimulator
    from focalsweep.capture.stage import ZaberStage

    opened = []

    def make(faults=None, homed=True, checksums=False, timeout_s=0.5):
        sim = ZaberSimulator(StageModel(homed=homed), faults=faults or Faults(), checksums=checksums)
        srv = PtyServer(sim)
        opened.append(srv)
        st = ZaberStage(srv.path, timeout_s=timeout_s, checksums=checksums)
        opened.append(st)
        return sim, st

    yield make
    for x in reversed(opened):
        x.close()


@pytest.fixture
def sim_camera():
    """A factory for the simulated camera the capture tests use: a point source (or ``scene``)
    through the tri-focal lens at 2 m, sensor 50.75 mm behind the lens at stage position 10 mm,
    hardware-triggered by ``sim``'s position trigger when a simulator is given."""
    from focalsweep.optics.doe import tri_focal
    from focalsweep.psf.optic import DOEOptic
    from focalsweep.scene.camera import SimulatedCamera

    def make(sim=None, scene="point", optic=None, **kw):
        kw.setdefault("window_px", 16)
        return SimulatedCamera(scene, optic=optic or DOEOptic(tri_focal()), depth_m=2.0, sensor_mm_at_start=50.75,
                               stage_mm_at_start=10.0, edges=(lambda: sim.trigger_edges) if sim is not None else None, **kw)

    return make
