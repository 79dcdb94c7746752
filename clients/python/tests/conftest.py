"""One local server for the whole session (each test that needs its own starts one)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from stance.client import Client


@pytest.fixture(scope="session")
def client() -> Iterator[Client]:
    with Client() as c:
        yield c
