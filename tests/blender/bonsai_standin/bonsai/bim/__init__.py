"""The stand-in's ``bonsai.bim``: the IFC store (:mod:`.ifc`) and the undo handlers (:mod:`.handler`)."""
