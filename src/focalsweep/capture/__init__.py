"""Capture layer: Zaber ASCII stage (codec, client, simulator), sweep-motion planning, the sweep
runner and its log, cameras (simulated, Aravis, files), the atomic capture store and PSF
calibration from point-source captures."""
