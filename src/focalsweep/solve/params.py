"""The solver's parameters (Eq. 4 and Eq. 5 weights, iterations, boundary model) and the
cross-channel reference table; see solve/api.py for how the defaults were chosen."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..errors import ConfigError
from ..renames import renamed
from .checks import check_positive

CHANNEL_NAMES = {"r": 0, "red": 0, "g": 1, "green": 1, "b": 2, "blue": 2}


@dataclass(frozen=True)
class SolverParams:
    """The solver's settings (Eq. 4 and Eq. 5 weights, iterations, boundary model); ``resolved()``
    fills the defaults and checks every value.

    Parameters
    ----------
    mu : float
        Eq. 4 data weight (8000 for noise sigma = 0.005 on [0, 1] images).
    rho_tv : float, optional
        Eq. 4 (TV) splitting weight; default mu / 30 (formerly ``lam``).
    alpha, beta, gamma : float
        Eq. 5 data, TV and cross-channel weights (alpha default mu).
    rho : float, optional
        Eq. 5 penalty; default alpha / 30.
    iterations_tv, iterations_cross : int
        Iterations of each phase.
    tol : float, optional
        Stop a phase when the relative change falls below it (checked every ``check_every``).
    isotropic : bool
        Isotropic (True) or anisotropic TV.
    reference : str or int
        Cross-channel references: ``"all"``, ``"g"`` (or r / b / an index), ``"refresh"``, ``"none"``.
    reference_sharpness : float
        When Eq. 5 follows, the Eq. 4 pass that makes its references (and its starting estimate)
        runs at data weight ``mu * reference_sharpness`` (``rho_tv`` scaled alike): 1 is the
        paper's scheme; larger gives sharper, noisier references that keep the texture TV smooths
        away (psf/solver_defaults.py records a value per lens, chosen on dead leaves). Eq. 5's
        weights and an Eq. 4-only solve are unchanged.
    cross : bool
        Run Eq. 5 after Eq. 4.
    boundary : str
        ``"unknown"`` (Almeida-Figueiredo: the image continues beyond its edges) or ``"mirror"``.
    rho_v : float, optional
        Unknown-boundary slack penalty; default alpha / 30.
    taper, clip : bool
        Taper the mirror padding; clip the result to [0, 1].

    Examples
    --------
    The splitting weights default to a thirtieth of the data weights; ``resolved()`` fills them:

    >>> import focalsweep as fs
    >>> p = fs.SolverParams(mu=4000.0, iterations_cross=0).resolved()
    >>> p.rho_tv, p.alpha, p.rho
    (133.33333333333334, 4000.0, 133.33333333333334)
    >>> fs.SolverParams(boundary="periodic").resolved()
    Traceback (most recent call last):
        ...
    focalsweep.errors.ConfigError: boundary must be 'unknown' or 'mirror', got 'periodic'.

    The same settings as keywords of :func:`deconvolve` (``deconvolve(image, psf, params=p)``, or
    ``deconvolve(image, psf, mu=4000.0, iterations_cross=0)``).
    """

    mu: float = 8000.0  # Eq. 4 data weight
    rho_tv: float | None = None  # Eq. 4 (TV only) splitting weight; default mu / 30 (formerly lam)
    alpha: float | None = None  # Eq. 5 data weight; default mu
    beta: float = 1.0  # Eq. 5 TV weight
    gamma: float = 0.75  # Eq. 5 cross-channel weight
    rho: float | None = None  # Eq. 5 penalty; default alpha / 30
    iterations_tv: int = 50
    iterations_cross: int = 50
    tol: float | None = None  # relative change to stop at (checked every check_every)
    check_every: int = 10
    isotropic: bool = True
    reference: str | int = "all"  # "all", "none", "refresh", or a channel ("g", 1, ...)
    reference_sharpness: float = 1.0  # the reference pass's data weight, in units of mu (only before Eq. 5)
    cross: bool = True
    boundary: str = "unknown"  # "unknown" (Almeida-Figueiredo) or "mirror" (periodic on mirror pad)
    rho_v: float | None = None  # unknown-boundary slack penalty; default alpha / 30
    taper: bool = True
    clip: bool = True

    def resolved(self) -> SolverParams:
        mu = check_positive("mu", self.mu, hint="mu <= 0 divides the DC term by zero; use e.g. 8000 for sigma = 0.005")
        rho_tv = check_positive("rho_tv", self.rho_tv if self.rho_tv is not None else mu / 30)
        alpha = check_positive("alpha", self.alpha if self.alpha is not None else mu, hint="alpha <= 0 divides the DC term by zero")
        rho = check_positive("rho", self.rho if self.rho is not None else alpha / 30)
        beta = check_positive("beta", self.beta, allow_zero=True)
        gamma = check_positive("gamma", self.gamma, allow_zero=True)
        sharp = check_positive("reference_sharpness", self.reference_sharpness,
                               hint="1 is the paper's scheme; larger values sharpen the cross-channel references")
        from ..validate import number

        its = {name: number("solver", name, getattr(self, name), lo=0, hi=10**6, integer=True)
               for name in ("iterations_tv", "iterations_cross")}
        check_every = number("solver", "check_every", self.check_every, lo=1, hi=10**6, integer=True)
        if self.tol is not None:
            check_positive("tol", self.tol)
        if not isinstance(self.boundary, str) or self.boundary not in ("unknown", "mirror"):
            raise ConfigError(f"boundary must be 'unknown' or 'mirror', got {self.boundary!r}.")
        if self.rho_v is not None:
            check_positive("rho_v", self.rho_v)
        for name in ("isotropic", "cross", "taper", "clip"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ConfigError(f"{name} must be True or False, got {getattr(self, name)!r}.")
        ref = self.reference
        if isinstance(ref, bool) or not isinstance(ref, (str, int, np.integer, type(None))):
            raise ConfigError(f"reference must be all, none, refresh or a channel (r, g, b or an index), got {ref!r}.")
        return replace(self, mu=mu, rho_tv=rho_tv, alpha=alpha, rho=rho, beta=beta, gamma=gamma, reference_sharpness=sharp,
                       check_every=check_every, **its)


SolverParams.__init__ = renamed(lam="rho_tv (the Eq. 4 splitting weight)")(SolverParams.__init__)  # type: ignore[method-assign]


def reference_table(n_channels: int, reference) -> tuple[np.ndarray, bool]:
    """(refs (C, M) with -1 for none, refresh?) for a reference mode."""
    C = n_channels
    if reference in ("all", "refresh"):
        refs = [[m for m in range(C) if m != c] for c in range(C)]
        refresh = reference == "refresh"
    elif reference in ("none", None):
        refs = [[] for _ in range(C)]
        refresh = False
    else:
        g = CHANNEL_NAMES.get(str(reference).lower(), reference)
        try:
            g = int(g)
        except (TypeError, ValueError):
            raise ConfigError(
                f"unknown reference {reference!r}; use all, none, refresh or a channel (r, g, b or an index)."
            ) from None
        if not 0 <= g < C:
            raise ConfigError(f"reference channel {reference!r} is outside 0..{C - 1}.")
        refs = [[g] if c != g else [] for c in range(C)]
        refresh = False
    M = max(1, max(len(r) for r in refs))
    table = np.full((C, M), -1, np.int32)
    for c, r in enumerate(refs):
        table[c, : len(r)] = r
    return table, refresh
