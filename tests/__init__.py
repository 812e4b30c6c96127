"""MPAR tests: one module per core module, folders mirroring ``mpar_addon/``."""
