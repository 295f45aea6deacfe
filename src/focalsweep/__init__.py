"""focalsweep: focal sweep imaging with multi-focal diffractive optics, on OpenCL.

Implements and extends Peng, Dun, Sun, Heide, Heidrich, "Focal Sweep Imaging with Multi-focal
Diffractive Optics" (ICCP 2018).
"""

__version__ = "0.1.0"
