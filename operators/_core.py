"""The bpy-free core, imported the same way whether this package is the installed extension's
``operators`` subpackage (core at ``..mpar_addon``) or the repository's top-level ``operators``
(core at top-level ``mpar_addon``, as the worker and the tests import it).

The always-needed core modules are attributes here; heavier or optional ones (IFC, session,
scene) are loaded on first use with :func:`load`, so registering the extension stays cheap.
"""

import importlib

try:
    from .. import mpar_addon as package
except ImportError:  # top-level package: the relative import goes beyond it
    import mpar_addon as package


def load(name: str):
    """``mpar_addon.<name>`` of the same copy of the core this package uses."""
    return importlib.import_module(f"{package.__name__}.{name}")


errors = load("errors")
fileio = load("fileio")
geometry = load("geometry")
overlay = load("overlay")
rig = load("rig")
tags = load("tags")
wall = load("wall")
MparError = errors.MparError
ConfigError = errors.ConfigError
GeometryError = errors.GeometryError


def require(name: str, what: str):
    """:func:`load`, with a missing module reported as one ``MparError`` line naming ``what``."""
    try:
        return load(name)
    except ImportError as e:
        raise errors.MparError(f"{what} is not available (mpar_addon.{name}: {e})") from None
