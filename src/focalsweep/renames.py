"""Names that changed meaning or spelling, and the clear error an old spelling gets.

One name per concept (issue: silent wrong science from names):

- ``sweep_length_mm`` / ``--sweep-length-mm``: how far the sensor travels during the exposure (s of
  Eq. 1; ``plan``, ``capture``, :func:`focalsweep.optics.thinlens.plan_sweep`).
- ``sensor_range_mm`` / ``--sensor-range-mm``: where the sensor is, START:END distances behind the
  lens in mm (``psf``, :class:`focalsweep.psf.builder.TableBuilder`, a plan's ``sensor_range_mm``).
- ``rho_tv``: the Eq. 4 (TV-only) splitting weight of :class:`focalsweep.solve.params.SolverParams`
  (formerly ``lam``, which read as a wavelength).

Both quantities were once called ``sweep_mm``: a value copied from ``plan --sweep-mm 0.5`` into
``psf --sweep-mm`` built a table for a sensor 0.5 mm behind the lens. The old spellings are refused
(never reinterpreted), with the new one in the message.
"""

from __future__ import annotations

import functools

from .errors import ConfigError

SWEEP_LENGTH = "sweep_length_mm (the sensor's travel during the exposure, mm, e.g. 0.5)"
SENSOR_RANGE = "sensor_range_mm (the sensor's START, END distances behind the lens, mm, e.g. (50.75, 51.25))"


def refuse_renamed(where: str, given, renames: dict[str, str]) -> None:
    """ConfigError if any old name of *renames* (old -> new, with what it means) is in *given*."""
    for old, new in renames.items():
        if old in given:
            raise ConfigError(f"{where}: {old}= is no longer accepted; it is now {new}. Nothing was computed.")


def renamed(**renames: str):
    """Decorator: a function (or ``__init__``) that refuses old keyword names with the new one."""

    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            refuse_renamed(fn.__qualname__.replace(".__init__", ""), kwargs, renames)
            return fn(*args, **kwargs)

        return inner

    return wrap


def old_option(old: str, new: str, meaning: str):
    """A hidden typer option for a removed spelling: given, the command stops with the new one."""
    import typer

    def refuse(value):
        if value is not None:
            raise ConfigError(f"{old} was renamed: use {new} ({meaning}). Nothing was computed.")
        return value

    return typer.Option(None, old, hidden=True, callback=refuse, expose_value=False)


# Modules that moved into the runtime/ and batch/ packages: importing the old path is refused with the
# new one (a ModuleNotFoundError that says where it is now), never served by a second copy.
MOVED_MODULES = {f"focalsweep.{m}": f"focalsweep.runtime.{m}" for m in (
    "device", "device_list", "device_choice", "icd", "typed_kernels", "tuning", "fft", "fft_sizes", "fft_choice")}
MOVED_MODULES.update({f"focalsweep.{m}": f"focalsweep.batch.{m}" for m in ("reconstruct", "cluster")})


class MovedModuleFinder:
    """A meta-path finder that answers only the old paths of MOVED_MODULES, with the new path."""

    @staticmethod
    def find_spec(name, path=None, target=None):
        new = MOVED_MODULES.get(name)
        if new is None:
            return None
        # name=new: `from focalsweep import fft` swallows an error that names the module it asked for
        raise ModuleNotFoundError(f"{name} moved to {new}: import it from there "
                                  f"(e.g. `from {new} import ...`).", name=new)
