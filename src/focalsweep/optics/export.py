"""Write a lens design to disk: TOML, height map (NPY float64 um, 16-bit TIFF), PNG preview."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..paths import atomic_write, file_sha256
from .designs import design_to_toml
from .doe import LensDesign

MAX_GRID = 4096  # 39 s and ~0.8 GB on a 2-core machine; 8192 took minutes and 3 GB (1.95 um pixels at 8 mm)


def write_design(
    design: LensDesign, out_dir: str | Path, *, grid: int = 1024, supersample: int = 4
) -> dict[str, Path]:
    """Render and write every file of *design* into *out_dir*; returns {kind: path}."""
    from ..errors import ConfigError
    from ..validate import number

    number("design", "--grid", grid, lo=2, hi=MAX_GRID, integer=True)
    number("design", "--supersample", supersample, lo=1, hi=64, integer=True)
    out = Path(out_dir)
    report = design.check_fabrication()
    height, cover, pitch_um = design.render_height_map(grid, supersample=supersample)
    if not np.isfinite(height).all():
        raise ConfigError(f"design {design.name!r}: the height map has non-finite values; nothing was written.")
    paths = design_paths(design, out)
    toml_text = design_to_toml(design)
    check_replaceable(paths, toml_text)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_write(paths["toml"], "w") as fh:
        fh.write(toml_text)
    with atomic_write(paths["npy"], "wb") as fh:
        np.save(fh, height)
    full_scale = max(design.max_height_um(f) for f in design.foci)
    counts = np.clip(np.rint(height / full_scale * 65535), 0, 65535).astype(np.uint16)
    meta = {
        "design": design.name,
        "content_hash": design.content_hash,
        "pitch_um": pitch_um,
        "um_per_count": full_scale / 65535,
        "units": "height in um = count * um_per_count; 0 outside the aperture",
    }
    import io

    import tifffile

    buf = io.BytesIO()
    tifffile.imwrite(buf, counts, description=json.dumps(meta), resolution=(1e4 / pitch_um, 1e4 / pitch_um), resolutionunit="CENTIMETER")
    with atomic_write(paths["tiff"], "wb") as fh:
        fh.write(buf.getvalue())
    _preview(design, height, pitch_um, report, paths["png"])
    # the files this run wrote, by hash: a later run replaces them only while they are unchanged
    files = {p.name: file_sha256(p) for k, p in paths.items() if k != "json"}
    info = {**report, **meta, "grid": grid, "supersample": supersample, FILES_KEY: files}
    with atomic_write(paths["json"], "w") as fh:
        json.dump(info, fh, indent=2)
    return paths


FILES_KEY = "files_written"


def design_paths(design: LensDesign, out_dir: str | Path) -> dict[str, Path]:
    """{kind: path} of the files :func:`write_design` writes for *design* into *out_dir*."""
    from ..paths import safe_name

    out, stem = Path(out_dir), safe_name(design.name)  # a name is never a path: "../x" stays inside out_dir
    return {"toml": out / f"{stem}.toml", "npy": out / f"{stem}-height.npy", "tiff": out / f"{stem}-height.tif",
            "png": out / f"{stem}-preview.png", "json": out / f"{stem}-fabrication.json"}


def check_replaceable(paths: dict[str, Path], toml_text: str) -> None:
    """Before anything is written: every existing file among *paths* is an unchanged output of an
    earlier ``design`` run here (listed with its hash in the fabrication report beside it) or, for
    the TOML, already holds what would be written; a user's own file is refused, never replaced."""
    from ..errors import ConfigError

    listed: dict = {}
    rep = paths["json"]
    if rep.is_file():
        try:
            doc = json.loads(rep.read_text())
        except (OSError, ValueError):
            doc = None
        if not (isinstance(doc, dict) and isinstance(doc.get(FILES_KEY), dict) and "content_hash" in doc):
            raise ConfigError(f"{rep} exists and is not a fabrication report of `focalsweep design`: move it, or choose "
                              "another --out (nothing was written).")
        listed = doc[FILES_KEY]
    for kind, p in paths.items():
        if kind == "json" or not p.exists():
            continue
        if p.is_file() and (listed.get(p.name) == file_sha256(p) or (kind == "toml" and p.read_text(errors="replace") == toml_text)):
            continue
        raise ConfigError(f"{p} exists and is not an unchanged output of an earlier `focalsweep design` here (its "
                          f"fabrication report lists what it wrote): move it, or choose another --out (nothing was written).")


def _preview(design: LensDesign, height: np.ndarray, pitch_um: float, report: dict, path: Path) -> None:
    from ..figures import subplots

    n = height.shape[0]
    half = n * pitch_um / 2e3
    fig, axes = subplots(1, 3, figsize=(13, 4.2), dpi=110)
    im = axes[0].imshow(height, extent=(-half, half, -half, half), cmap="viridis", origin="lower")
    axes[0].set_title(f"{design.name}: height map [µm]")
    axes[0].set_xlabel("x [mm]")
    axes[0].set_ylabel("y [mm]")
    fig.colorbar(im, ax=axes[0], shrink=0.8)
    # zoom on the outer rim (finest zones) at the full resolution of a fine render
    r_out = design.aperture_radius_mm
    x = np.linspace(r_out - 0.06, r_out, 600)
    y = np.linspace(-0.03, 0.03, 300)
    X, Y = np.meshgrid(x, y)
    axes[1].imshow(design.height_um(X, Y), extent=(x[0], x[-1], y[0], y[-1]), origin="lower", cmap="viridis", aspect="auto")
    axes[1].set_title("rim detail (point-sampled, 0.1 µm)")
    axes[1].set_xlabel("x [mm]")
    r = np.linspace(0, min(r_out, 0.6), 4000)
    for ang in sorted({0.0, 2 * np.pi / max(1, design.fusion.n_sectors) * 0.5}):
        axes[2].plot(r, design.height_um(r * np.cos(ang), r * np.sin(ang)), lw=0.5, label=f"θ = {np.degrees(ang):.0f}°")
    axes[2].set_xlabel("r [mm]")
    axes[2].set_ylabel("height [µm]")
    axes[2].set_title("radial profile near the axis")
    axes[2].legend(fontsize=7)
    foci = ", ".join(f"{f.focal_length_mm:g} mm @ {f.design_wavelength_nm:g} nm" for f in design.foci)
    fig.suptitle(
        f"{design.name} [{design.content_hash}]: {design.fusion.scheme}, {design.levels} levels, "
        f"{2 * design.phase_order}π, {design.material}; finest zone {report['finest_zone_um']:.2f} µm, "
        f"level {report['finest_level_um']:.2f} µm, depth {report['max_etch_depth_um']:.2f} µm\nfoci: {foci}",
        fontsize=8,
    )
    fig.tight_layout()
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png")
