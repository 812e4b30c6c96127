"""The project's own exception types.  Every error a user can cause is an ``MparError``.

The command-line tools catch ``MparError`` at the top, print its one-line message and exit
non-zero; the API raises it for the caller to handle.
"""

from __future__ import annotations


class MparError(Exception):
    """Base of every error MPAR raises on bad input or an unusable state."""


class GeometryError(MparError, ValueError):
    """Degenerate geometric input: too few or collinear points, NaN, a singular matrix."""


class ConfigError(MparError, ValueError):
    """A malformed or inconsistent layout, scene, rig or config file."""


class SourceError(MparError):
    """A frame source that cannot be opened or stops giving frames."""


class SinkError(MparError):
    """An output that cannot be opened or written."""


class IfcError(MparError):
    """An IFC file that cannot be read, or a request it cannot satisfy."""


class ScanError(MparError):
    """Bad RF-scanner input: wrong shape, NaN, missing tag, corrupt recording or map."""
