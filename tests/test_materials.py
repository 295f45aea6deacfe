import numpy as np
import pytest

from focalsweep.errors import ConfigError
from focalsweep.optics.materials import refractive_index


def test_fused_silica_d_line():
    assert refractive_index("fused_silica", 587.6) == pytest.approx(1.45846, abs=1e-5)


def test_fused_silica_known_values():
    # Malitson 1965 table values
    assert refractive_index("fused_silica", 486.1) == pytest.approx(1.46313, abs=2e-5)
    assert refractive_index("fused_silica", 656.3) == pytest.approx(1.45637, abs=2e-5)


def test_bk7_d_line():
    assert refractive_index("N-BK7", 587.56) == pytest.approx(1.5168, abs=1e-4)


def test_normal_dispersion_vectorised():
    lam = np.linspace(400, 700, 31)
    n = refractive_index("fused_silica", lam)
    assert n.shape == lam.shape and np.all(np.diff(n) < 0)


def test_errors():
    with pytest.raises(ConfigError, match="known materials"):
        refractive_index("unobtainium", 550)
    with pytest.raises(ConfigError, match="outside"):
        refractive_index("fused_silica", 100)
