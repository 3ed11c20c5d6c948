"""Shared fixtures. bpy and Mesa write caches under HOME / XDG_CACHE_HOME: point them at a temp dir."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

_TMP_HOME = tempfile.mkdtemp(prefix="sphear-test-home-")
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_TMP_HOME, "cache"))
if not os.environ.get("SPHEAR_KEEP_HOME"):
    os.environ["HOME"] = _TMP_HOME

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """``../shared/data`` next to the repository (override with SPHEAR_SHARED_DATA)."""
    env = os.environ.get("SPHEAR_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    d = shared_data_dir()
    if not (d / "ict_facekit" / "ict_facekit_light.npz").is_file():
        pytest.skip(f"open source data not found at {d} (set SPHEAR_SHARED_DATA)")
    return d


@pytest.fixture(scope="session")
def template():
    from sphear_core.template.template import load_template

    return load_template()


@pytest.fixture(scope="session")
def ict(shared_data):
    from sphear_core.template.sources import load_ict

    return load_ict(shared_data)
