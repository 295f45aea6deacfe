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


def save_png(fig, path) -> None:
    """Write *fig* as PNG to *path* atomically (a temporary file, then renamed)."""
    from .paths import atomic_write

    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png")
