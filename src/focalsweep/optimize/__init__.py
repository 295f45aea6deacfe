"""Beyond the paper's two lenses: an image-free merit of a design (merit.py), to rank and search
fusion schemes."""
