"""Shared test fixtures.  Core tests run without Blender; Blender tests import bpy themselves."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SHARED_IFC = ROOT.parent / "shared" / "ifc"


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def shared_ifc() -> Path:
    if not SHARED_IFC.is_dir():
        pytest.skip(f"the shared IFC models are not at {SHARED_IFC}")
    return SHARED_IFC
