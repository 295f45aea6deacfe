"""Beyond the paper's two lenses: search the fusion schemes for the best lens of a depth range,
sweep and sensor.

- merit.py: an image-free merit of a design (expected Wiener PSNR over depth);
- space.py: the searched family of ring-sector lenses, as a map from [0, 1]^n to a design;
- search.py: CMA-ES over it, logged, resumable, parallel;
- protocol.py: the Table 1 protocol (simulated captures, TV + cross-channel) as a function;
- report.py: the figures and the protocol's comparison with the paper's lenses;
- run.py: :func:`optimize_lens`, what ``focalsweep optimize`` runs.
"""
