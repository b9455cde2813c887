"""Decoders that misbehave, for the isolation tests (imported by name in the child)."""

from __future__ import annotations

import os
import time
from typing import Any


def hang(item: Any, limits: Any) -> None:
    """Never finishes (within any test's patience)."""
    time.sleep(600)


def crash(item: Any, limits: Any) -> None:
    """Dies the way a memory-unsafe native decoder does."""
    os.abort()


def allocate(item: Any, limits: Any) -> int:
    """Asks for ``item`` bytes and touches them."""
    block = bytearray(item)
    return len(block)


def echo(item: Any, limits: Any) -> Any:
    return item
