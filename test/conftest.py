"""Shared fixtures: the real scans of ../shared/data (skipped when absent) and seeded generators."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

_SHARED_DATA = Path(os.environ.get("DPCR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


@pytest.fixture
def shared_data() -> Path:
    """Path of ../shared/data with its manifest; skips the test when the folder is not beside the checkout, or
    fails it when DPCR_REQUIRE_SHARED_DATA=1 (CI, which must see the real scans: .ci/run sets it)."""
    return shared_data_root()


def shared_data_root() -> Path:
    """What the shared_data fixture gives, for fixtures of a wider scope."""
    if not (_SHARED_DATA / "manifest.json").is_file():
        _missing(f"real scans not found at {_SHARED_DATA} (they live beside the checkout, not in it)")
    return _SHARED_DATA


def _missing(message: str) -> None:
    """Skip the test for want of real data beside the checkout, or fail it when DPCR_REQUIRE_SHARED_DATA=1."""
    if os.environ.get("DPCR_REQUIRE_SHARED_DATA") == "1":
        pytest.fail(message + "; DPCR_REQUIRE_SHARED_DATA=1 asks for it")
    pytest.skip(message)


@pytest.fixture
def real_pool(shared_data) -> Path:
    """Path of ../shared/data/real_pool; skips without it, or fails when DPCR_REQUIRE_SHARED_DATA=1."""
    root = shared_data / "real_pool"
    if not (root / "manifest.json").is_file():
        _missing(f"no real_pool at {root}")
    return root


@pytest.fixture
def shared_manifest(shared_data) -> dict:
    return json.loads((shared_data / "manifest.json").read_text())


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(scope="module")
def context():
    """An rclpy context of the test module's own (the ROS tests: real rclpy and DDS)."""
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)
