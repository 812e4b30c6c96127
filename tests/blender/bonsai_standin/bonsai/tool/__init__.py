"""The stand-in's ``bonsai.tool``: ``Ifc``, with the behaviour of Bonsai's ``tool.Ifc`` (see
the package docstring)."""

from __future__ import annotations


class IfcStore:
    file = None
    path = ""
    id_map: dict = {}


class Ifc:
    @classmethod
    def get(cls):
        return IfcStore.file

    @classmethod
    def set(cls, ifc) -> None:
        IfcStore.file = ifc

    @classmethod
    def get_path(cls) -> str:
        return IfcStore.path

    @classmethod
    def run(cls, command: str, **kwargs):
        import ifcopenshell.api

        return ifcopenshell.api.run(command, IfcStore.file, **kwargs)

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
        return IfcStore.id_map.get(element.id())

    @classmethod
    def link(cls, element, obj) -> None:
        IfcStore.id_map[element.id()] = obj
        obj.BIMObjectProperties.ifc_definition_id = element.id()
