"""MPAR core: mobile projector-based AR for construction walls, free of Blender.

numpy and OpenCV only (ifcopenshell for the IFC modules); never ``bpy`` or ``mathutils``.
Conventions are stated once in :mod:`mpar_addon.geometry`.
"""

import os as _os

# The core's matrices are 3x3 to 9-column: OpenBLAS's threads only add latency (a 3x3 inverse
# took up to 4 ms on the 2-core machine while they spun) and compete with OpenCV's threads.
# Takes effect when mpar_addon is imported before numpy (the worker and benches make sure).
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from .errors import ConfigError, GeometryError, IfcError, MparError, ScanError, SinkError, SourceError

__all__ = ["MparError", "GeometryError", "ConfigError", "SourceError", "SinkError", "IfcError", "ScanError"]
__version__ = "0.1.0"
