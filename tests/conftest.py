"""Test-session settings shared by every folder."""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

_CACHE: list[str] = []


def pytest_configure(config):
    # Plans cached by campaigns go to a folder of this session, never to the user's cache.
    if "COMPANION_CACHE_DIR" not in os.environ:
        _CACHE.append(tempfile.mkdtemp(prefix="companion-test-cache-"))
        os.environ["COMPANION_CACHE_DIR"] = _CACHE[0]


def pytest_unconfigure(config):
    for path in _CACHE:
        shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="session")
def shipped_predictor():
    """The shipped CNN and LSTM (PyTorch) for a 10 s carry, loaded once for the whole run (read-only)."""
    from companion.idob import load_predictor

    return load_predictor(None, 10.0)
