"""Shared test fixtures: the real samples in ../shared/fixtures (skipped when absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_FIXTURES = Path(os.environ.get("VAP_SHARED_FIXTURES", REPO.parent / "shared" / "fixtures"))


def pytest_configure(config: pytest.Config) -> None:
    """Keep tests small and predictable on 2-core CI machines."""
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a hard dependency
        pass


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    """../shared/fixtures, or skip the test when this clone has none."""
    if not SHARED_FIXTURES.is_dir():
        pytest.skip(f"real fixtures not found at {SHARED_FIXTURES}")
    return SHARED_FIXTURES


@pytest.fixture(scope="session")
def noxi_va_dir(fixtures_dir: Path) -> Path:
    path = fixtures_dir / "noxi_va"
    if not path.is_dir():
        pytest.skip("fixtures/noxi_va not present")
    return path


@pytest.fixture(scope="session")
def grid_dir(fixtures_dir: Path) -> Path:
    path = fixtures_dir / "grid"
    if not path.is_dir():
        pytest.skip("fixtures/grid not present")
    return path


@pytest.fixture(scope="session")
def talknet_keys_path(fixtures_dir: Path) -> Path:
    path = fixtures_dir / "talknet" / "talknet_keys.json"
    if not path.is_file():
        pytest.skip("fixtures/talknet/talknet_keys.json not present")
    return path
