"""A PSF table as an ``xarray.Dataset`` and back (``PSFTable.to_xarray`` / ``PSFTable.from_xarray``).

The dataset: ``psf`` (channel, depth, y, x) with coordinates ``channel`` (letters), ``depth_m``
(m, inf allowed), ``y_um`` / ``x_um`` (pixel centres from the kernel's centre, at ``pitch_um``);
``energy_outside`` and ``energy_lost`` as (channel, depth) variables, so a selection keeps them in
step; every other provenance attribute as a dataset attribute (lists and dicts as JSON text, as the
HDF5 file keeps them), and CF's ``Conventions`` / ``title``. ``from_xarray`` reads the channels
from the coordinate, so ``ds.sel(channel=["g"])`` is a one-channel table. The halo is not carried
(a dataset holds one grid): a table's halo stays in its HDF5 file.
"""

from __future__ import annotations

import json

import numpy as np

from ..errors import ConfigError

ENERGIES = ("energy_outside", "energy_lost")


def to_xarray(table):
    """``table`` (a PSFTable) as an xarray Dataset (see the module notes)."""
    import xarray as xr

    C, D, h, w = table.psf.shape
    pitch = table.attrs.get("pitch_um")
    p = float(np.ravel(pitch)[0]) if pitch is not None else 1.0
    dims = ("channel", "depth", "y", "x")
    data: dict[str, tuple] = {"psf": (dims, np.asarray(table.psf), {"long_name": "swept pixel-integrated PSF (each entry sums to 1)"})}
    for key in ENERGIES:
        if table.attrs.get(key) is not None:
            data[key] = (("channel", "depth"), table.energy(key), {"long_name": f"{key} (share of the light entering the aperture)"})
    coords = {"channel": list(table.channels), "depth_m": ("depth", np.asarray(table.depth_m), {"units": "m"}),
              "y_um": ("y", (np.arange(h) - h // 2) * p, {"units": "um"}),
              "x_um": ("x", (np.arange(w) - w // 2) * p, {"units": "um"})}
    attrs: dict[str, object] = {"Conventions": "CF-1.8", "title": f"focalsweep PSF table ({table.channels})"}
    for k, v in table.attrs.items():
        if k in ENERGIES or k == "channels":
            continue
        attrs[k] = v if isinstance(v, (str, int, float, np.integer, np.floating)) else json.dumps(v, default=str)
    return xr.Dataset(data, coords=coords, attrs=attrs)


def _scalar(v):
    """An attribute as netCDF round trips give it back (``array([6.45])``) squeezed to a number."""
    a = np.asarray(v)
    return a.reshape(-1)[0].item() if a.dtype.kind in "iuf" and a.size == 1 else v


def from_xarray(ds, table_class):
    """A *table_class* (PSFTable) from a Dataset of :func:`to_xarray`'s layout (after selections, or
    read back from netCDF); ConfigError when it has no ``psf`` (channel, depth, y, x)."""
    if "psf" not in getattr(ds, "data_vars", {}):
        raise ConfigError("the dataset has no 'psf' variable: pass one made by PSFTable.to_xarray (or read from a table).")
    da = ds["psf"].transpose("channel", "depth", "y", "x")
    channels = "".join(str(c) for c in np.atleast_1d(ds["channel"].values))
    attrs = {k: _scalar(v) for k, v in ds.attrs.items() if k not in ("Conventions", "title")}
    for key in ENERGIES:
        if key in ds.data_vars:
            attrs[key] = json.dumps(ds[key].transpose("channel", "depth").values.tolist())
    depth = np.atleast_1d(np.asarray(ds["depth_m"].values, dtype=np.float64))
    return table_class(np.asarray(da.values, dtype=np.float64), depth, channels, attrs)
