"""What every MPAR operator shares: failures as one report line (:class:`MparOperatorMixin`),
Blender's progress counter (:class:`Progress`), the checks of input and output paths, and the
cheap poll helpers that say why an operator is unavailable."""

from __future__ import annotations

from pathlib import Path

import bpy

from . import _core as core
from . import blender_tools as tools
from . import conventions as cv
from . import ifc_bridge

#: Options of a path property that takes ``//`` (relative to the .blend, resolved with
#: ``bpy.path.abspath``).  Blender 4.5 and later flag such a path as unsupported (red in the UI, a
#: warning when an operator is called with one) unless the property says it supports it; the
#: option does not exist before 4.5.
BLEND_RELATIVE = {"PATH_SUPPORTS_BLEND_RELATIVE"} if bpy.app.version >= (4, 5, 0) else set()


class MparOperatorMixin:
    """``execute`` runs ``self.run(context)`` and turns every failure into one ERROR report and
    CANCELLED, here and nowhere else: an ``MparError`` (bad input: its message), an ``OSError``
    (a file that cannot be read or written: the path and the system's reason), and anything else
    (a bug: one line naming the operator, the traceback printed to the system console only).
    ``run`` returns an INFO message or None."""

    def execute(self, context):
        try:
            message = self.run(context)
        except core.MparError as e:
            return self._fail(str(e))
        except OSError as e:
            where = e.filename or ""
            return self._fail(f"{where}: {e.strerror or e}" if where else str(e.strerror or e))
        except Exception as e:  # a bug, not bad input: still a report, the details in the console
            import traceback

            traceback.print_exc()
            return self._fail(
                f"{self.bl_label} failed unexpectedly ({type(e).__name__}: {e}); see the system console"
            )
        if message:
            self.report({"INFO"}, message)
        return {"FINISHED"}

    def _fail(self, message: str) -> set[str]:
        # One line: a report is shown in the status bar, where a second line is lost.
        self.report({"ERROR"}, " ".join(message.split()) or f"{self.bl_label} failed")
        return {"CANCELLED"}


class Progress:
    """Blender's progress indicator (the counter at the mouse cursor) over a long step: a
    ``progress(done, total)`` callback for the core, shown as 0..1000.  ``Progress.last`` keeps
    the last run's values (what the tests read; Blender shows nothing without a window)."""

    SCALE = 1000
    last: list[int] = []

    def __init__(self, context):
        self.wm = context.window_manager
        self.values: list[int] = []

    def __enter__(self):
        self.wm.progress_begin(0, self.SCALE)
        Progress.last = self.values
        return self

    def __call__(self, done: int, total: int) -> None:
        value = int(self.SCALE * min(max(done, 0), total) / total) if total > 0 else 0
        self.wm.progress_update(value)
        self.values.append(value)

    def __exit__(self, *exc):
        self.wm.progress_end()
        return False


# -- paths: checked before anything changes, each refusal one line naming the path ---------------


def input_file(raw: str, what: str, error=core.ConfigError) -> Path:
    """The existing file at ``raw`` (Blender's ``//`` resolved); ``error`` for a folder or nothing."""
    if not raw:
        raise error(f"choose the {what}")
    path = Path(bpy.path.abspath(raw))
    if path.is_dir():
        raise error(f"{path} is a folder; choose the {what} inside it")
    if not path.is_file():
        raise error(f"{what} not found: {path}")
    return path


def output_file(raw: str, what: str) -> Path:
    """Where to write ``what``: not a folder, and its folder (made if missing) not a file."""
    if raw.startswith("//") and not bpy.data.filepath:
        raise core.ConfigError(f"save the .blend first, or give an absolute path for the {what}")
    path = Path(bpy.path.abspath(raw))
    if not path.name or path.is_dir():
        raise core.ConfigError(f"{path} is a folder; give a file name for the {what}")
    output_dir(str(path.parent), f"folder of the {what}")
    return path


def output_dir(raw: str, what: str) -> Path:
    """The folder ``raw`` for ``what``; refused when it (or a parent) is a file, and when it is
    relative to an unsaved .blend (Blender resolves ``//`` against the working folder then)."""
    if raw.startswith("//") and not bpy.data.filepath:
        raise core.ConfigError(f"save the .blend first, or give an absolute path for the {what}")
    path = Path(bpy.path.abspath(raw))
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                raise core.ConfigError(f"{p} is a file, not a folder (the {what})")
            break
    return path


# -- poll helpers: cheap, read-only, they say why an operator is unavailable ---------------------


def has_role(context, role: str) -> bool:
    return any(o.get(cv.ROLE) == role for o in context.scene.objects)


def poll_needs(cls, context, *roles: str) -> bool:
    if context.scene is None or not hasattr(context.scene, "mpar"):
        cls.poll_message_set("MPAR is not registered for this scene")
        return False
    why = {
        cv.ROLE_WALL: "Add a wall first (MPAR > Add Wall)",
        cv.ROLE_TAG: "The wall has no tags yet (MPAR > Tag Grid)",
        cv.ROLE_RIG: "Add a projector rig first (MPAR > Add Rig)",
        cv.ROLE_OBSERVER: "Add an observer first (MPAR > Add Observer)",
        cv.ROLE_IFC: "Import an IFC model first",
    }
    for role in roles:
        if not has_role(context, role):
            cls.poll_message_set(why[role])
            return False
    return True


def poll_ifc_model(cls, context) -> bool:
    """False (saying so) when there is no IFC model to work on: none imported, no Bonsai project."""
    if not context.scene.mpar.ifc_path and ifc_bridge.bonsai_ifc_path() is None:
        cls.poll_message_set("Import an IFC model first")
        return False
    return True


def poll_absent(cls, context, role: str, why: str) -> bool:
    """False (saying ``why``) when the scene already has an object of ``role``."""
    if has_role(context, role):
        cls.poll_message_set(why)
        return False
    return True


ONE_WALL = "The scene has a wall already (MPAR uses one wall)"


def out_dir(context) -> Path:
    raw = context.scene.mpar.output_dir or "//mpar_out/"
    if raw.startswith("//") and not bpy.data.filepath:
        raise core.ConfigError(
            "save the .blend first, or set an absolute output folder (relative '//' paths need a saved file)"
        )
    return output_dir(raw, "output folder")


def active_observer(context):
    props = context.scene.mpar
    obj = context.active_object
    if obj is not None and obj.get(cv.ROLE) == cv.ROLE_OBSERVER:
        return obj
    if props.observer is not None:
        return props.observer
    obs = tools.objects_with_role(context.scene, cv.ROLE_OBSERVER)
    if not obs:
        raise core.ConfigError("no observer in the scene (MPAR > Add Observer)")
    return obs[0]
