"""Every swarm a test starts makes its credentials in ~/.sirl/<swarm> (docs/security.md): the
tests run under a home of their own, so that none is left in the user's."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(autouse=True, scope="session")
def _home(tmp_path_factory):
    before = os.environ.get("HOME")
    os.environ["HOME"] = str(tmp_path_factory.mktemp("home"))
    yield
    if before is None:
        del os.environ["HOME"]
    else:
        os.environ["HOME"] = before
