"""The closed sets of values the command line's options take, as enums, so the parser catches a
typo (``--fft nosuch``: "Invalid value ... is not one of 'host', 'vkfft', 'reikna'", exit 2) and
``--help`` lists them. Written out (importing the tables they mirror would cost the command line
0.4 s at start); tests/test_cli.py checks each against the library's own table."""

from __future__ import annotations

from enum import StrEnum


def _choice(name: str, values) -> type[StrEnum]:
    return StrEnum(name, [(str(v), str(v)) for v in values])  # type: ignore[return-value]


FFTName = _choice("FFTName", ("host", "vkfft", "reikna"))  # fft.BACKENDS
Precision = _choice("Precision", ("float32", "float64"))
Accuracy = _choice("Accuracy", ("fast", "default", "high"))  # psf.settings.PRESETS
Sensor = _choice("Sensor", ("gs3", "synthetic"))  # optics.sensor.SENSORS
Channels = _choice("Channels", ("rgb", "mono"))
Spectrum = _choice("Spectrum", ("narrowband", "broadband"))
PSFMethod = _choice("PSFMethod", ("auto", "radial", "2d"))
Transform = _choice("Transform", ("auto", "mft", "fft"))
Boundary = _choice("Boundary", ("unknown", "mirror"))
Gating = _choice("Gating", ("auto", "trigger", "software"))
