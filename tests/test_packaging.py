"""Kernels must be found from the repository, from FOCALSWEEP_KERNEL_DIR and from a built wheel."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from focalsweep.errors import KernelNotFoundError
from focalsweep.paths import atomic_write, kernel_dir

REPO = Path(__file__).resolve().parents[1]
KERNEL_FILES = sorted(p.name for p in (REPO / "kernels").iterdir() if p.suffix in (".cl", ".h"))


def test_repository_has_kernels():
    assert "fft.cl" in KERNEL_FILES and "common.h" in KERNEL_FILES


def test_kernel_dir_found_from_checkout():
    d = kernel_dir()
    assert sorted(p.name for p in d.iterdir() if p.suffix in (".cl", ".h")) == KERNEL_FILES


def test_kernel_dir_env_override(tmp_path, monkeypatch):
    (tmp_path / "x.cl").write_text("__kernel void k() {}\n")
    monkeypatch.setenv("FOCALSWEEP_KERNEL_DIR", str(tmp_path))
    assert kernel_dir() == tmp_path


def test_kernel_dir_env_override_bad(tmp_path, monkeypatch):
    monkeypatch.setenv("FOCALSWEEP_KERNEL_DIR", str(tmp_path / "missing"))
    with pytest.raises(KernelNotFoundError, match="FOCALSWEEP_KERNEL_DIR"):
        kernel_dir()


@pytest.mark.slow
def test_wheel_contains_every_kernel(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(tmp_path), str(REPO)],
        capture_output=True, text=True,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (wheel,) = tmp_path.glob("focalsweep-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for f in KERNEL_FILES:
        assert f"focalsweep/kernels/{f}" in names, f"{f} missing from the wheel"


def test_atomic_write_keeps_old_file_on_error(tmp_path):
    target = tmp_path / "a.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_write(target, "w") as fh:
            fh.write("partial")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]
