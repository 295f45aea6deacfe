"""What one solve ran, as a record (instead of a dict the caller passes in to be filled)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class SolveReport:
    """The device, FFT backend, grid and iterations of one :func:`deconvolve` (or :class:`Solver`
    call), returned with ``return_report=True``.

    Parameters
    ----------
    device, precision : str
        The OpenCL device (its description) and the precision it ran in.
    fft, fft_backend : str
        The FFT choice as logged, and the backend's name (host, vkfft, reikna).
    padded_shape : tuple of int
        The padded grid the transforms ran on.
    channels : int
    boundary : str
        ``"unknown"`` or ``"mirror"``.
    reference : str or int
        The cross-channel references used (``"none"`` when Eq. 5 did not run, ``"given"`` when the
        caller passed them, ``references=``).
    iterations : int
        Iterations run, both phases counted (fewer than asked when ``tol`` stopped them).
    solve_s : float
        Seconds on the device for the iterations.
    params : dict
        Every solver setting, resolved.
    admm_shrink : str or None
        The shrinkage kernel's pixels per work-item / work-group and why.
    convergence : tuple of dict
        With ``tol`` or a callback: per check, iteration (both phases counted), phase, rel_change
        and elapsed_s.

    Examples
    --------
    >>> import focalsweep as fs
    >>> img = np.random.default_rng(0).random((24, 24))
    >>> out, report = fs.deconvolve(img, np.ones((3, 3)) / 9, iterations_tv=4, return_report=True)
    >>> report.iterations, report.fft_backend, report.boundary
    (4, 'host', 'unknown')
    >>> {"device", "fft_backend", "iterations", "params"} <= set(report.as_dict())  # what sidecars record
    True
    """

    device: str
    precision: str
    fft: str
    fft_backend: str
    padded_shape: tuple[int, ...]
    channels: int
    boundary: str
    reference: str | int
    iterations: int
    solve_s: float
    params: dict = field(default_factory=dict)
    admm_shrink: str | None = None
    convergence: tuple[dict, ...] = ()

    def as_dict(self) -> dict:
        """As JSON sidecars and run logs record it (the keys ``info=`` was filled with)."""
        d = {"device": self.device, "precision": self.precision, "fft": self.fft, "fft_backend": self.fft_backend,
             "padded_shape": list(self.padded_shape), "channels": self.channels, "boundary": self.boundary,
             "reference": self.reference, "iterations": self.iterations, "solve_s": self.solve_s,
             "params": dict(self.params)}
        if self.admm_shrink is not None:
            d["admm_shrink"] = self.admm_shrink
        if self.convergence:
            d["convergence"] = list(self.convergence)
        return d
