"""The command line's range strings: depths (``1.5:9:11``, ``2,3,inf``) and sensor positions."""

from __future__ import annotations

import math

import numpy as np

from ..errors import ConfigError
from ..sensor_range import SensorRange

MAX_DEPTHS = 1024


def parse_depths(text: str) -> list[float]:
    """'1.5:9:11' -> 11 depths from 1.5 to 9 m evenly spaced in 1/u (defocus is linear in 1/u);
    '2,3,inf' -> a list."""
    try:
        if ":" in text:
            ta, tb, tn = text.split(":")
            a, b, n = float(ta), float(tb), int(tn)
            if not (0 < a < b) or not math.isfinite(a) or math.isnan(b) or n < 1:
                raise ValueError
            if n > MAX_DEPTHS:
                raise ConfigError(f"depths {text!r}: at most {MAX_DEPTHS} depths in a table (each is a set of PSFs); "
                                  "give fewer, e.g. 1.5:9:11.")
            if n == 1:
                return [a]
            inv = np.linspace(1 / a, 0.0 if math.isinf(b) else 1 / b, n)
            return [float(1 / v) if v > 0 else math.inf for v in inv]
        vals = [math.inf if t.strip() == "inf" else float(t) for t in text.split(",")]
        if any(math.isnan(v) or v <= 0 for v in vals):
            raise ValueError
        if len(set(vals)) != len(vals):
            raise ConfigError(f"depths {text!r} list a distance twice; give each depth once.")
        return vals
    except ConfigError:
        raise
    except ValueError:
        raise ConfigError(f"depths {text!r}: use NEAR:FAR:COUNT (e.g. 1.5:9:11) or a list like 2,3,inf (metres, > 0).") from None


def parse_sweep(text: str) -> SensorRange:
    """'50.75:51.25' or one distance '51' (a static sensor), validated (sensor_range.SensorRange)."""
    return SensorRange.of(str(text))
