"""Shared fixtures of the body-model tests (imported by tests/conftest.py)."""

import pytest


@pytest.fixture(scope="session")
def body_model():
    """The process-wide Anny body model (its one-time cache is built on the first run)."""
    from avatar.body.model import load_body_model

    return load_body_model()
