"""Matplotlib figures without pyplot: every plotting function makes a
:class:`matplotlib.figure.Figure` of its own (no global state, no backend switched, so a
notebook's inline backend and an interactive session are left as they were) and returns it; the
command line saves it atomically as PNG (``save_png``)."""

from __future__ import annotations


def subplots(nrows: int = 1, ncols: int = 1, *, figsize=(6.4, 4.8), dpi: int = 100, squeeze: bool = True, **kw):
    """(Figure, axes) like ``pyplot.subplots``, on a Figure that belongs to no pyplot window."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    return fig, fig.subplots(nrows, ncols, squeeze=squeeze, **kw)


def check_png_target(path, what: str = "--out") -> None:
    """Before drawing: *path* names a .png file, and replaces only a PNG (a table, capture, design or
    log named as the figure's output is refused, never overwritten). ConfigError otherwise."""
    from pathlib import Path

    from .errors import ConfigError
    from .paths import check_output_file, check_replaceable, written_as

    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{what} {p} is a folder; give a file name ending in .png (nothing was written).")
    if p.suffix.lower() != ".png":
        raise ConfigError(f"{what} {p}: figures are written as PNG; give a name ending in .png (nothing was written).")
    check_output_file(p, what)
    check_replaceable(p, "PNG image", what, ours=lambda q: written_as(q, "figure"))  # a photo, a capture's preview: refused


def save_png(fig, path) -> None:
    """Write *fig* as PNG to *path* atomically (a temporary file, then renamed), after
    :func:`check_png_target`."""
    from .paths import SOFTWARE, atomic_write

    check_png_target(path)
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", metadata={"Software": f"{SOFTWARE} figure"})
