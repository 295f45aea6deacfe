"""A Zaber-like linear stage: trapezoidal motion on an injectable clock, and the ASCII protocol
served on a pty (``focalsweep stage simulate``).

Motion: every move is planned from the current position and velocity (so a new command pre-empts
a running one smoothly), with the maxspeed and accel settings; positions are reported in whole
microsteps; moves outside the limits are rejected (BADDATA); WR is set until ``home``; a stall can
be injected mid-move (FS, the stage stops). Faults for tests: drop, delay, garble or truncate the
next replies, stray alert lines, unplug (close the pty), refuse to start.
"""

from __future__ import annotations

import math
import os
import threading
import time
import tty
from dataclasses import dataclass, field

from .zaber import SPEED_FACTOR, ACCEL_FACTOR, format_alert, format_reply, parse_command


class VirtualClock:
    def __init__(self, t: float = 0.0):
        self.t = float(t)

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


@dataclass
class Phase:
    t0: float
    x0: float
    v0: float
    a: float
    dur: float  # math.inf for an endless cruise

    def at(self, t: float) -> tuple[float, float]:
        dt = min(max(t - self.t0, 0.0), self.dur)
        return self.x0 + self.v0 * dt + 0.5 * self.a * dt * dt, self.v0 + self.a * dt


def plan_move(t0: float, x0: float, v0: float, target: float, vmax: float, amax: float) -> list[Phase]:
    """Time-optimal trapezoid from (x0, v0) to rest at target, |v| <= vmax, |a| <= amax."""
    d = target - x0
    if abs(d) < 1e-12 and abs(v0) < 1e-12:
        return []
    s = math.copysign(1.0, d) if abs(d) > 1e-12 else -math.copysign(1.0, v0)
    u = v0 * s
    if u < 0 or u * u / (2 * amax) > abs(d) + 1e-9:
        # moving away, or too fast to stop in time: come to rest first, then plan again
        t1 = abs(v0) / amax
        ph = Phase(t0, x0, v0, -math.copysign(amax, v0), t1)
        x1, _ = ph.at(t0 + t1)
        return [ph] + plan_move(t0 + t1, x1, 0.0, target, vmax, amax)
    D = abs(d)
    vp = min(vmax, math.sqrt(amax * D + u * u / 2))
    phases, t, x = [], t0, x0
    if abs(vp - u) > 1e-12:
        acc = s * amax if vp > u else -s * amax
        ph = Phase(t, x, v0, acc, abs(vp - u) / amax)
        phases.append(ph)
        t += ph.dur
        x, _ = ph.at(t)
    d_dec = vp * vp / (2 * amax)
    cruise = abs(target - x) - d_dec
    if cruise > 1e-12:
        ph = Phase(t, x, s * vp, 0.0, cruise / vp)
        phases.append(ph)
        t += ph.dur
        x, _ = ph.at(t)
    if vp > 0:
        phases.append(Phase(t, x, s * vp, -s * amax, vp / amax))
    return phases


def plan_velocity(t0: float, x0: float, v0: float, v: float, amax: float) -> list[Phase]:
    dv = v - v0
    ph = [Phase(t0, x0, v0, math.copysign(amax, dv), abs(dv) / amax)] if abs(dv) > 1e-12 else []
    t1 = t0 + (ph[0].dur if ph else 0.0)
    x1 = ph[0].at(t1)[0] if ph else x0
    return ph + [Phase(t1, x1, v, 0.0, math.inf)]


@dataclass
class Faults:
    drop: int = 0  # replies to swallow
    delay_s: float = 0.0  # added to every reply
    garble: int = 0
    truncate: int = 0
    stray_alerts: int = 0  # alert lines to send before the next replies
    stall_at_s: float | None = None  # clock time at which a running move stalls (FS)
    refuse_start: bool = False


@dataclass
class StageModel:
    clock: object = field(default_factory=lambda: time.monotonic)
    microstep_um: float = 0.047625
    limit_min: int = 0
    limit_max: int = 524288  # ~25 mm
    maxspeed: int = 153600  # native: microsteps/s x 1.6384
    accel: int = 205  # native: microsteps/s^2 x 1.6384 / 10000
    homed: bool = False
    position0: float = 200000.0

    def __post_init__(self):
        self.phases: list[Phase] = []
        self._rest = float(self.position0)
        self.stalled = False
        self.limit_hit = False

    # native -> physical
    def vmax(self) -> float:
        return self.maxspeed / SPEED_FACTOR

    def amax(self) -> float:
        return self.accel / ACCEL_FACTOR

    def state(self, t: float | None = None) -> tuple[float, float]:
        t = self.clock() if t is None else t
        if not self.phases:
            return self._rest, 0.0
        for ph in self.phases:
            if t < ph.t0 + ph.dur:
                x, v = ph.at(t)
                break
        else:
            x, v = self.phases[-1].at(t)
            v = 0.0 if math.isfinite(self.phases[-1].dur) else v
        if x <= self.limit_min or x >= self.limit_max:  # a velocity move ends at a limit
            x = min(max(x, self.limit_min), self.limit_max)
            self._rest, self.phases, v = x, [], 0.0
        return x, v

    def busy(self, t: float | None = None) -> bool:
        t = self.clock() if t is None else t
        if not self.phases:
            return False
        last = self.phases[-1]
        if t >= last.t0 + last.dur:
            self._rest = last.at(last.t0 + last.dur)[0]
            self.phases = []
            return False
        self.state(t)
        return bool(self.phases)

    def position_steps(self) -> int:
        return int(round(self.state()[0]))

    def _start(self, phases):
        t = self.clock()
        self.busy(t)
        x, _ = self.state(t)
        self._rest = x
        self.phases = phases
        self.stalled = False

    def move_abs(self, target: float):
        t = self.clock()
        x, v = self.state(t)
        self._start(plan_move(t, x, v, float(target), self.vmax(), self.amax()))

    def move_vel(self, speed_native: int):
        t = self.clock()
        x, v = self.state(t)
        self._start(plan_velocity(t, x, v, speed_native / SPEED_FACTOR, self.amax()))

    def stop(self):
        t = self.clock()
        x, v = self.state(t)
        if abs(v) < 1e-12:
            self._start([])
            return
        stop_at = x + math.copysign(v * v / (2 * self.amax()), v)
        self._start(plan_move(t, x, v, stop_at, self.vmax(), self.amax()))

    def estop(self):
        x, _ = self.state()
        self._rest, self.phases = x, []

    def stall(self):
        x, _ = self.state()
        self._rest, self.phases, self.stalled = x, [], True

    def home(self):
        self.homed = True
        self.move_abs(self.limit_min)


class ZaberSimulator:
    """The protocol: one command line in, reply lines out (with faults applied)."""

    def __init__(self, model: StageModel | None = None, *, device: int = 1, checksums: bool = False,
                 faults: Faults | None = None, device_id: int = 50081):
        self.model = model or StageModel()
        self.device = device
        self.checksums = checksums
        self.faults = faults or Faults()
        self.device_id = device_id
        self.trigger_edges: list[tuple[float, int]] = []  # (clock time, position) when a trigger fired
        self.trigger_at: int | None = None

    def warning(self) -> str:
        m = self.model
        if m.stalled:
            return "FS"
        if not m.homed:
            return "WR"
        return "--"

    def _reply(self, axis, msg_id, flag, data):
        status = "BUSY" if self.model.busy() else "IDLE"
        return format_reply(self.device, axis, msg_id, flag, status, self.warning(), data, with_checksum=self.checksums)

    def handle(self, raw: bytes) -> list[bytes]:
        f, m = self.faults, self.model
        if f.stall_at_s is not None and m.clock() >= f.stall_at_s and m.busy():
            m.stall()
            f.stall_at_s = None
        try:
            device, axis, msg_id, cmd, _ = parse_command(raw)
        except (ValueError, UnicodeDecodeError):
            return [format_reply(self.device, 0, None, "RJ", "IDLE", "--", "BADCOMMAND")]
        if device not in (0, self.device):
            return []
        if axis not in (0, 1):
            return [self._reply(axis, msg_id, "RJ", "BADAXIS")]
        words = cmd.split()
        out = self._dispatch(axis, msg_id, words)
        lines = [format_alert(self.device, 1, "IDLE", "--", "stray")] * f.stray_alerts + out
        f.stray_alerts = 0
        if f.drop:
            f.drop -= 1
            return []
        if f.garble and lines:
            f.garble -= 1
            lines[-1] = b"@0\xff1 OK ##" + lines[-1][9:]
        if f.truncate and lines:
            f.truncate -= 1
            lines[-1] = lines[-1][: len(lines[-1]) // 2] + b"\r\n"
        return lines

    def _dispatch(self, axis, msg_id, w):
        m = self.model
        R = lambda flag, data="0": [self._reply(axis, msg_id, flag, data)]  # noqa: E731
        try:
            if not w:
                return R("OK")
            if w[0] == "get" and len(w) == 2:
                val = {"pos": m.position_steps(), "limit.min": m.limit_min, "limit.max": m.limit_max,
                       "maxspeed": m.maxspeed, "accel": m.accel, "device.id": self.device_id}.get(w[1])
                return R("RJ", "BADCOMMAND") if val is None else R("OK", str(val))
            if w[0] == "set" and len(w) == 3:
                v = int(w[2])
                if w[1] == "maxspeed" and 1 <= v <= 10 * 153600:
                    m.maxspeed = v
                elif w[1] == "accel" and 1 <= v <= 32767:
                    m.accel = v
                else:
                    return R("RJ", "BADDATA")
                return R("OK")
            if w[0] == "move" and len(w) == 3:
                v = int(w[2])
                if w[1] == "abs" or w[1] == "rel":
                    target = v if w[1] == "abs" else m.position_steps() + v
                    if not m.limit_min <= target <= m.limit_max:
                        return R("RJ", "BADDATA")
                    m.move_abs(target)
                    return R("OK")
                if w[1] == "vel":
                    if abs(v) > m.maxspeed:
                        return R("RJ", "BADDATA")
                    m.move_vel(v)
                    return R("OK")
            if w == ["stop"]:
                m.stop()
                return R("OK")
            if w == ["estop"]:
                m.estop()
                return R("OK")
            if w == ["home"]:
                m.home()
                return R("OK")
            if w[0] == "trigger" and len(w) == 2:  # simplified position trigger: record when pos passes N
                self.trigger_at = int(w[1])
                return R("OK")
        except ValueError:
            return R("RJ", "BADDATA")
        return R("RJ", "BADCOMMAND")

    def poll_trigger(self):
        if self.trigger_at is not None and self.model.position_steps() >= self.trigger_at:
            self.trigger_edges.append((self.model.clock(), self.model.position_steps()))
            self.trigger_at = None


class PtyServer:
    """Serves a simulator on a pty; ``path`` is what a client opens."""

    def __init__(self, sim: ZaberSimulator):
        if sim.faults.refuse_start:
            raise RuntimeError("simulator refused to start (fault knob refuse_start)")
        self.sim = sim
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # else early writes echo back as commands
        self.path = os.ttyname(self.slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self):
        buf = b""
        while not self._stop.is_set():
            try:
                import select

                r, _, _ = select.select([self.master], [], [], 0.02)
                self.sim.poll_trigger()
                if not r:
                    continue
                chunk = os.read(self.master, 4096)
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                out = self.sim.handle(line + b"\n")
                if self.sim.faults.delay_s:
                    time.sleep(self.sim.faults.delay_s)
                for o in out:
                    try:
                        os.write(self.master, o)
                    except OSError:
                        return

    def unplug(self):
        """Close the pty under the client's feet."""
        self._stop.set()
        # wait for the serving thread first: once closed, the fd numbers may be reused by the next
        # pty, and a thread still selecting on them would answer for the wrong device
        if threading.current_thread() is not self._thread:
            self._thread.join(2.0)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass

    close = unplug
