"""BIM content: IFC models (loading, meshes, the wall face), silhouettes on the wall, styled overlays, write-back of detections, the ``python -m mpar_addon.bim.cli`` command."""
