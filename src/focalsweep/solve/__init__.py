"""Reconstruction: TV (Eq. 4) and TV + cross-channel (Eq. 5) deconvolution on OpenCL."""

from .api import SolverParams, deconvolve, deconvolve_tiled  # noqa: F401
