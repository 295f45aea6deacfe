"""Optics: thin-lens sweep planning (Eq. 1), materials, diffractive lens designs."""
