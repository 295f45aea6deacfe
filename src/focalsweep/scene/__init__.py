"""Scenes and simulated captures (Eq. 2: b_c = K_c i_c + n)."""
