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


def _fixture_path(fixtures_dir: Path, *parts: str) -> Path:
    """A path inside the real fixtures, or skip the test when this clone lacks it."""
    path = fixtures_dir.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"fixtures/{'/'.join(parts)} not present")
    return path


@pytest.fixture(scope="session")
def noxi_va_dir(fixtures_dir: Path) -> Path:
    return _fixture_path(fixtures_dir, "noxi_va")


@pytest.fixture(scope="session")
def grid_dir(fixtures_dir: Path) -> Path:
    return _fixture_path(fixtures_dir, "grid")


@pytest.fixture(scope="session")
def talknet_keys_path(fixtures_dir: Path) -> Path:
    return _fixture_path(fixtures_dir, "talknet", "talknet_keys.json")
