"""Capture layer: Zaber ASCII stage (codec, client, simulator) and sweep-motion planning.
The sweep runner, cameras, capture store and PSF calibration are not built yet."""
