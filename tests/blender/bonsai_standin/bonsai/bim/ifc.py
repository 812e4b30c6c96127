"""The stand-in's ``bonsai.bim.ifc.IfcStore``: the open project and Bonsai's IFC undo history.

As Bonsai's: an IFC operator runs through :meth:`IfcStore.execute_ifc_operator` (which
``tool.Ifc.Operator.execute`` calls), inside a transaction of the project's
``ifcopenshell.file`` (its own undo: ``begin_transaction`` / ``end_transaction`` / ``undo`` /
``redo``); the step goes into :attr:`IfcStore.history` under a key that is also written into the
scene (``scene.BIMProperties.last_transaction``), so that Blender's undo, which restores the
scene, tells the ``undo_post`` / ``redo_post`` handlers (:mod:`.handler`) how far to roll
Bonsai's history back or forward.  Linking an object to an entity inside a step is recorded in
it too.  Only this part of Bonsai's store is here.
"""

from __future__ import annotations

import uuid


def _bim_props():
    import bpy

    return bpy.context.scene.BIMProperties


class IfcStore:
    file = None
    path = ""
    id_map: dict = {}
    guid_map: dict = {}
    current_transaction = ""
    last_transaction = ""
    history: list = []
    future: list = []

    @staticmethod
    def purge() -> None:
        IfcStore.file, IfcStore.path = None, ""
        IfcStore.id_map, IfcStore.guid_map = {}, {}
        IfcStore.current_transaction = IfcStore.last_transaction = ""
        IfcStore.history, IfcStore.future = [], []

    @staticmethod
    def get_file():
        return IfcStore.file

    # -- links between entities and objects, recorded in the current step ----------------------

    @staticmethod
    def link_element(element, obj) -> None:
        IfcStore.id_map[element.id()] = obj
        gid = getattr(element, "GlobalId", None)
        if gid:
            IfcStore.guid_map[gid] = obj
        obj.BIMObjectProperties.ifc_definition_id = element.id()
        if IfcStore.history:
            data = {"id": element.id(), "obj": obj.name, **({"guid": gid} if gid else {})}
            IfcStore.history[-1]["operations"].append(
                {
                    "rollback": IfcStore.rollback_link_element,
                    "commit": IfcStore.commit_link_element,
                    "data": data,
                }
            )

    @staticmethod
    def rollback_link_element(data) -> None:
        IfcStore.id_map.pop(data["id"], None)
        if "guid" in data:
            IfcStore.guid_map.pop(data["guid"], None)

    @staticmethod
    def commit_link_element(data) -> None:
        import bpy

        obj = bpy.data.objects.get(data["obj"])
        IfcStore.id_map[data["id"]] = obj
        if "guid" in data:
            IfcStore.guid_map[data["guid"]] = obj

    # -- transactions --------------------------------------------------------------------------

    @staticmethod
    def get_ifc_file_undo_callback(callback_type: str):
        def callback(_data) -> None:
            if callback_type == "UNDO":
                IfcStore.file.undo()
            else:
                IfcStore.file.redo()

        return callback

    @staticmethod
    def execute_ifc_operator(operator, context, event=None, method: str = "EXECUTE"):
        _bim_props().is_dirty = True
        top_level = not IfcStore.current_transaction or method == "MODAL"
        if top_level:
            IfcStore.begin_transaction(operator)
            if IfcStore.file is not None:
                IfcStore.file.begin_transaction()
            # every operator has at least one operation in its step
            IfcStore.add_transaction_operation(operator, rollback=lambda d: True, commit=lambda d: True)
        else:
            operator.transaction_key = IfcStore.current_transaction

        def end_top_level() -> None:
            if top_level:
                if IfcStore.file is not None:
                    IfcStore.file.end_transaction()
                    IfcStore.add_transaction_operation(
                        operator,
                        rollback=IfcStore.get_ifc_file_undo_callback("UNDO"),
                        commit=IfcStore.get_ifc_file_undo_callback("REDO"),
                    )
                IfcStore.end_transaction(operator)

        try:
            if method == "EXECUTE":
                result = operator._execute(context)
            elif method == "INVOKE":
                result = operator._invoke(context, event)
            else:
                result = operator._modal(context, event)
        except BaseException:
            end_top_level()  # as Bonsai: what the failed operator changed stays undoable
            raise
        end_top_level()
        return result

    @staticmethod
    def begin_transaction(operator) -> None:
        IfcStore.current_transaction = str(uuid.uuid4()) + operator.__class__.__name__
        operator.transaction_key = IfcStore.current_transaction

    @staticmethod
    def end_transaction(operator) -> None:
        IfcStore.current_transaction = ""
        operator.transaction_key = ""

    @staticmethod
    def add_transaction_operation(operator, rollback=None, commit=None) -> None:
        key = getattr(operator, "transaction_key", None)
        data = getattr(operator, "transaction_data", None)
        _bim_props().last_transaction = key
        IfcStore.last_transaction = key
        rollback = rollback or getattr(operator, "rollback", lambda d: True)
        commit = commit or getattr(operator, "commit", lambda d: True)
        op = {"rollback": rollback, "commit": commit, "data": data}
        if IfcStore.history and IfcStore.history[-1]["key"] == key:
            IfcStore.history[-1]["operations"].append(op)
        else:
            IfcStore.history.append({"key": key, "operations": [op]})
        IfcStore.future = []

    @staticmethod
    def undo(until_key: str | None = None) -> None:
        while IfcStore.history:
            if IfcStore.history[-1]["key"] == until_key:
                return
            event = IfcStore.history.pop()
            for op in event["operations"][::-1]:
                op["rollback"](op["data"])
            IfcStore.future.append(event)

    @staticmethod
    def redo(until_key: str | None = None) -> None:
        seen = False
        while IfcStore.future:
            if seen and IfcStore.future[-1]["key"] != until_key:
                return
            if IfcStore.future[-1]["key"] == until_key:
                seen = True
            event = IfcStore.future.pop()
            for op in event["operations"]:
                op["commit"](op["data"])
            IfcStore.history.append(event)
