"""MPAR core: mobile projector-based AR for construction walls, free of Blender.

numpy and OpenCV only (ifcopenshell for the IFC modules); never ``bpy`` or ``mathutils``.
Conventions are stated once in :mod:`mpar_addon.geometry`.
"""

from .errors import ConfigError, GeometryError, IfcError, MparError, ScanError, SinkError, SourceError

__all__ = ["MparError", "GeometryError", "ConfigError", "SourceError", "SinkError", "IfcError", "ScanError"]
__version__ = "0.1.0"
