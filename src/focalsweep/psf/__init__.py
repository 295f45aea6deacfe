"""PSFs: tables of swept, pixel-integrated PSFs (and, with the PSF engine, their computation)."""
