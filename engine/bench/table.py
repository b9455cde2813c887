"""One benchmark table: its title, headers, rows of formatted cells and notes."""

from __future__ import annotations

from dataclasses import dataclass, field

#: Columns of words, left-aligned in text (numbers are right-aligned).
TEXT_COLUMNS = ("note", "verdict", "unit", "split", "geometry")


@dataclass(frozen=True)
class Table:
    """One table: a title, column headers, rows of formatted cells and notes below it."""

    title: str
    headers: list[str]
    rows: list[list[str]]
    part: str = "accuracy"
    notes: list[str] = field(default_factory=list)
