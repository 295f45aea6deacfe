"""Capture layer: Zaber ASCII stage (codec, client, simulator). Sweep capture, cameras and PSF
calibration are not built yet."""
