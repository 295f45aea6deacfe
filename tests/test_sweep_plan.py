"""Sweep-motion planning (capture/sweep.py): the stage at constant speed inside the exposure window."""

from __future__ import annotations

import pytest

from focalsweep.capture.simulator import StageModel, VirtualClock


def test_sweep_plan_keeps_acceleration_outside_the_window():
    from focalsweep.capture.sweep import plan_sweep_motion

    p = plan_sweep_motion(5.0, 0.5, 500.0, 4.0, limits_mm=(0.0, 25.0), max_speed_mm_s=10.0)
    assert p.velocity_mm_s == pytest.approx(1.0)  # 0.5 mm in 0.5 s
    assert p.pretravel_mm == pytest.approx(1.0**2 / (2 * 4.0) + 0.02)
    assert p.accel_fraction_of_sweep == pytest.approx(0.25)  # "a quarter of the sweep on slow actuators"
    t_open, t_close = p.window_times_s()
    assert t_close - t_open == pytest.approx(0.5)
    # on the simulator's motion model, the stage is at constant speed inside the window; plan with
    # the acceleration the stage really gets (its native accel setting is an integer)
    steps = 0.047625e-3
    accel_native = int(4.0 / steps * 1.6384 / 1e4)
    p = plan_sweep_motion(5.0, 0.5, 500.0, accel_native * 1e4 / 1.6384 * steps, limits_mm=(0.0, 25.0), max_speed_mm_s=10.0)
    t_open, _ = p.window_times_s()
    clock = VirtualClock()
    m = StageModel(clock=clock, homed=True, position0=p.approach_mm / steps, limit_max=10**7,
                   maxspeed=int(round(p.velocity_mm_s / steps * 1.6384)), accel=accel_native)
    m.move_abs(p.overrun_mm / steps)
    clock.advance(t_open + 1e-3)
    v_in = m.state()[1] * steps
    x_open = m.state()[0] * steps
    assert v_in == pytest.approx(p.velocity_mm_s, rel=1e-3)
    assert x_open == pytest.approx(p.start_mm, abs=2e-3)


def test_sweep_plan_errors():
    from focalsweep.capture.sweep import plan_sweep_motion
    from focalsweep.errors import ConfigError

    with pytest.raises(ConfigError, match="above the stage"):
        plan_sweep_motion(5.0, 0.5, 10.0, 4.0, limits_mm=(0, 25), max_speed_mm_s=10.0)
    with pytest.raises(ConfigError, match="outside the stage range"):
        plan_sweep_motion(0.05, 0.5, 500.0, 4.0, limits_mm=(0, 25), max_speed_mm_s=10.0)
    with pytest.raises(ConfigError, match="exposure"):
        plan_sweep_motion(5.0, 0.5, 0.0, 4.0, limits_mm=(0, 25), max_speed_mm_s=10.0)
