"""What a capture or reconstruction may replace: NAME.tif, its preview NAME.png and its sidecar
NAME.json are replaced only where focalsweep wrote them in the same role (``"capture"`` for
simulate and the capture store, ``"reconstruction"`` for reconstruct): a user's own TIFF, photo or
JSON of that name, a capture where a reconstruction goes (or the reverse), is refused unchanged."""

from __future__ import annotations

import json
from pathlib import Path

from .errors import ConfigError
from .paths import SOFTWARE, check_output_file, check_replaceable, file_sha256, written_as

IMAGE_HASH = "image_sha256"  # the sidecar's record of its image's bytes (write_image)
IMAGE_FILE = "image_file"  # ... and of its name (NAME.tif and NAME.npy would share NAME.json)
SIDECAR_KEYS = {IMAGE_HASH, IMAGE_FILE, "kind", "sensor", "lens", "depth_m", "source", "scene"}  # any one: ours


def sidecar(path: Path) -> Path:
    return path.with_suffix(".json")


def role_of(meta: dict) -> str:
    """The role a capture's metadata gives it (its TIFF's Software tag is ``focalsweep ROLE``)."""
    return "reconstruction" if meta.get("kind") == "reconstruction" else "capture"


def software_tag(role: str) -> str:
    return f"{SOFTWARE} {role}"


def _sidecar_doc(path: Path) -> dict | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and SIDECAR_KEYS & doc.keys() else None


def _ours_sidecar(path: Path, role: str) -> bool:
    doc = _sidecar_doc(path)
    return doc is not None and role_of(doc) == role


def _ours_tiff(path: Path, role: str) -> bool:
    if written_as(path, role):
        return True
    doc = _sidecar_doc(sidecar(path))  # written before the Software tag: its sidecar names it by content
    return doc is not None and role_of(doc) == role and doc.get(IMAGE_HASH) == file_sha256(path)


def _ours_preview(path: Path, role: str) -> bool:
    tif = path.with_suffix(".tif")
    return written_as(path, "preview") or (tif.is_file() and _ours_tiff(tif, role))


def check_capture_target(path: str | Path, *, preview: bool = True, what: str = "the capture",
                         role: str = "capture") -> Path:
    """Before any work: NAME.tif, its preview and sidecar replace only files focalsweep wrote as
    *role*; anything else of those names is refused (ConfigError, nothing written)."""
    if (p := check_output_file(path, what)).suffix.lower() not in (".tif", ".tiff"):
        raise ConfigError(f"{what} {p}: captures are written as TIFF; give a name ending in .tif (nothing was written).")
    check_replaceable(p, "TIFF image", what, ours=lambda q: _ours_tiff(q, role))
    if preview:
        check_replaceable(p.with_suffix(".png"), "PNG image", f"{what}'s preview", ours=lambda q: _ours_preview(q, role))
    check_replaceable(sidecar(p), "JSON sidecar", f"{what}'s sidecar", ours=lambda q: _ours_sidecar(q, role))
    return p
