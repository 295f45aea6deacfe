"""The command line's range strings: depths (``1.5:9:11``, ``2,3,inf``) and sensor positions."""

from __future__ import annotations

import math

import numpy as np

from ..errors import ConfigError


def parse_depths(text: str) -> list[float]:
    """'1.5:9:11' -> 11 depths from 1.5 to 9 m evenly spaced in 1/u (defocus is linear in 1/u);
    '2,3,inf' -> a list."""
    try:
        if ":" in text:
            ta, tb, tn = text.split(":")
            a, b, n = float(ta), float(tb), int(tn)
            if not (0 < a < b) or not math.isfinite(a) or math.isnan(b) or n < 1:
                raise ValueError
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
    except ValueError:
        raise ConfigError(f"depths {text!r}: use NEAR:FAR:COUNT (e.g. 1.5:9:11) or a list like 2,3,inf (metres, > 0).") from None


def parse_sweep(text: str) -> tuple[float, float]:
    try:
        if ":" in text:
            a, b = (float(v) for v in text.split(":"))
        else:
            a = b = float(text)
    except ValueError:
        raise ConfigError(f"sweep {text!r}: use START:END in mm (e.g. 50.75:51.25) or one distance.") from None
    if not (math.isfinite(a) and math.isfinite(b)) or a <= 0 or b < a:
        raise ConfigError(f"sweep {text!r}: need finite 0 < START <= END (sensor distances in mm).")
    return a, b
