"""Reconstruction: TV (Eq. 4) and TV + cross-channel (Eq. 5) deconvolution on OpenCL."""

from .api import Solver, SolverParams, deconvolve, deconvolve_tiled  # noqa: F401
