"""Fixtures shared by the fitting tests."""

from __future__ import annotations

import pytest

from facerecon.fitting.template import load_template


@pytest.fixture(scope="session")
def template():
    """The shipped template head (read-only in every test that takes it)."""
    return load_template()
