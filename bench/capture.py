"""Sweep capture timing on the stage simulator over a real pty: when does the exposure open,
against when the stage really passed the start position?

    python bench/capture.py [--sweeps 10] [--out bench/results]

Truth: the simulator's own position trigger, whose edge time is found on the motion model (exact,
on the same monotonic clock). Modes: ``trigger`` (the exposure starts on that edge), ``software``
(ours: a software trigger at the planned opening, timed from the midpoint of the move command's
round trip, never starting a poll that would end after the opening) and the reference a user
would write first, ``poll`` (trigger when a position poll first reports the start position). For
the software modes the table also shows how well the jitter the runner logs (from its position
log) matches the true error.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from focalsweep import __version__
from focalsweep.capture.camera import Camera, Frame
from focalsweep.capture.runner import SweepSettings, run_sweep
from focalsweep.capture.servers import PtyServer
from focalsweep.capture.simulator import StageModel, ZaberSimulator
from focalsweep.capture.stage import ZaberStage
from focalsweep.capture.store import CaptureStore
from focalsweep.paths import write_text_atomic

START = 10.0


class NullCamera(Camera):
    """Records when it was triggered; returns a blank frame."""

    name = "null"

    def __init__(self, edges=None):
        self.edges = edges
        self.hardware_trigger = edges is not None
        self.t = None

    def configure(self, exposure_ms, trigger):
        self.mode = trigger
        self.n = len(self.edges()) if self.edges else 0
        return {"camera": "null", "trigger": trigger}

    def trigger(self):
        self.t = time.monotonic()
        return self.t

    def fetch(self, record, timeout_s=5.0):
        t0 = self.edges()[self.n][0] if self.mode == "hardware" else self.t
        return Frame(np.zeros((4, 4), np.uint16), {"exposure_start_s": t0})


class PollCamera(NullCamera):
    """The reference: ignores the runner's planned trigger and fires on the first poll at START."""

    def trigger(self):
        return time.monotonic()

    def on_poll(self, p):
        if self.t is None and p["pos_mm"] >= START:
            self.t = time.monotonic()


def one(mode, tmp):
    sim = ZaberSimulator(StageModel(homed=True))
    srv = PtyServer(sim)
    st = ZaberStage(srv.path, timeout_s=0.5)
    try:
        cam = NullCamera(lambda: sim.trigger_edges) if mode == "trigger" else (PollCamera() if mode == "poll" else NullCamera())
        # the truth: the simulator's trigger armed at the start position in every mode
        s = SweepSettings(start_mm=START, gating="trigger" if mode == "trigger" else "software", jitter_bound_ms=1e9)
        if mode != "trigger":
            sim.handle(f"/1 1 trigger 1 when 1 pos >= {st.steps(START)}\n".encode())
            sim.handle(b"/1 1 trigger 1 enable 1\n")
        folder = tmp / f"{mode}-{time.monotonic_ns()}"
        e = run_sweep(st, cam, s, CaptureStore(folder), on_poll=cam.on_poll if mode == "poll" else None)
        t_edge = sim.trigger_edges[0][0]
        t_open = cam.t if mode != "trigger" else t_edge
        meta = json.loads((folder / e["manifest"]).read_text())
        logged = meta["sweep_log"].get("software_jitter_ms") if mode == "software" else None
        return (t_open - t_edge) * 1e3, logged, meta["sweep_log"]["achieved"]
    finally:
        st.close()
        srv.close()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweeps", type=int, default=10)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        res = {}
        for mode in ("trigger", "software", "poll"):
            res[mode] = [one(mode, tmp) for _ in range(args.sweeps)]
            err = np.array([r[0] for r in res[mode]])
            a = [r[2] for r in res[mode]]
            line = (f"| {mode} | {np.median(np.abs(err)):.3f} | {np.percentile(np.abs(err), 95):.3f} | {np.abs(err).max():.3f} | "
                    f"{np.mean(err):+.3f} | {statistics.median(x['speed_error'] for x in a):+.2e} | "
                    f"{statistics.median(x['nonuniformity'] for x in a):.2%} | {statistics.median(x['polls_in_window'] for x in a):.0f} |")
            rows.append(line)
            print(line)
        sw = res["software"]
        dev = np.array([r[0] - r[1] for r in sw if r[1] is not None])
    ratio = np.median(np.abs([r[0] for r in res["poll"]])) / max(np.median(np.abs([r[0] for r in res["software"]])), 1e-6)
    L = ["# Sweep capture timing on the stage simulator (pty, real time)", "",
         f"- date {_dt.date.today()}; focalsweep {__version__}; python {platform.python_version()}; {platform.machine()}",
         f"- command: `python bench/capture.py {' '.join(argv if argv is not None else sys.argv[1:])}`; "
         f"{args.sweeps} sweeps of 0.5 mm in 500 ms per mode", "",
         "Exposure-start error = when the exposure opened − when the stage passed the start position (the simulator's "
         "exact trigger edge), ms.", "",
         "| gating | median abs error | p95 | max | mean | speed error (median) | non-uniformity (median) | polls in window |",
         "|---|---|---|---|---|---|---|---|"] + rows + [
         "", f"Ours (software, planned) against the reference (software, first poll at the start): "
             f"{ratio:.1f}× smaller median error.",
         f"The jitter the runner logs for software gating (from its position log) differs from the true error by "
         f"median {np.median(np.abs(dev)):.3f} ms, max {np.abs(dev).max():.3f} ms."]
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / "capture.md", "\n".join(L) + "\n")
    print("\n".join(L[-3:]))
    print(f"wrote {args.out / 'capture.md'}")


if __name__ == "__main__":
    main()
