"""Shared fixtures. Append only: several areas use this file."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: real data lives beside the repo (``../shared/data``); a user's fresh clone has none
SHARED_DATA = Path(os.environ.get("IDNREFINE_SHARED_DATA", ROOT.parent / "shared" / "data"))


def shared_dataset(name: str) -> Path:
    """Path of a real dataset, or skip the test with a reason where it is absent."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"real data {path} is absent (it lives in ../shared/data beside the repo)")
    return path


@pytest.fixture(scope="session")
def tum_frame() -> Path:
    return shared_dataset("tum-frame")


@pytest.fixture(scope="session")
def hololens() -> Path:
    return shared_dataset("hololens-000")


@pytest.fixture(scope="session")
def sacre_coeur() -> Path:
    return shared_dataset("sacre-coeur")
