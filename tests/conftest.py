"""Shared test fixtures. Tests run on CPU with small configs; MJX tests compile once per session."""
import os
import pathlib

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")

REPO = pathlib.Path(__file__).resolve().parents[1]


def _pt_labels_dir():
    env = os.environ.get("PREFMMT_PT_LABELS")
    if env:
        return pathlib.Path(env)
    return REPO.parent / "shared" / "pt_human_labels"


@pytest.fixture(scope="session")
def pt_labels_dir():
    """PT's real human labels; skip with a reason when they are not on this machine."""
    path = _pt_labels_dir()
    if not path.is_dir():
        pytest.skip(f"PT human labels not found at {path} (set PREFMMT_PT_LABELS to their folder)")
    return path
