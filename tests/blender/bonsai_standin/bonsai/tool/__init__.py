"""The stand-in's ``bonsai.tool``: ``Ifc`` (with ``Ifc.Operator``) and ``Blender.get_bim_props``,
behaving as Bonsai's (see the package docstring)."""

from __future__ import annotations

from ..bim.ifc import IfcStore

__all__ = ["Blender", "Ifc", "IfcStore"]


class Blender:
    @classmethod
    def get_bim_props(cls):
        import bpy

        return bpy.context.scene.BIMProperties


class Ifc:
    @classmethod
    def get(cls):
        return IfcStore.get_file()

    @classmethod
    def set(cls, ifc) -> None:
        IfcStore.file = ifc

    @classmethod
    def get_path(cls) -> str:
        return IfcStore.path

    @classmethod
    def run(cls, command: str, **kwargs):
        import ifcopenshell.api

        return ifcopenshell.api.run(command, IfcStore.get_file(), **kwargs)

    @classmethod
    def get_entity(cls, obj):
        if IfcStore.file is None:
            return None
        props = getattr(obj, "BIMObjectProperties", None)
        if props is not None and props.ifc_definition_id:
            try:
                return IfcStore.file.by_id(props.ifc_definition_id)
            except RuntimeError:
                return None
        return None

    @classmethod
    def get_object(cls, element):
        obj = IfcStore.id_map.get(element.id())
        try:
            return obj if obj is not None and obj.name is not None else None
        except ReferenceError:  # removed from Blender (e.g. by its undo)
            return None

    @classmethod
    def link(cls, element, obj) -> None:
        IfcStore.link_element(element, obj)

    class Operator:
        """Operators that edit IFC data inherit this and implement ``_execute``; ``execute``
        runs it inside a transaction of Bonsai's undo history (``IfcStore.execute_ifc_operator``)."""

        transaction_key = ""
        transaction_data = None

        def execute(self, context):
            IfcStore.execute_ifc_operator(self, context)
            return {"FINISHED"}

        def _execute(self, context) -> None:
            raise NotImplementedError("IFC operator must implement _execute method.")
