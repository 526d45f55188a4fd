"""Film ids of grid positions, as recipes and the simulated slide name them.

A film's id is its row's letters then its column number: rows run A..Z, then AA, AB, ... as
spreadsheet columns do, so every row of a grid of any size gets its own letters ("AA1").
"""

from __future__ import annotations


def row_letters(row: int) -> str:
    """The letters of a 0-based grid row: 0 -> "A", 25 -> "Z", 26 -> "AA", 701 -> "ZZ"."""
    if row < 0:
        raise ValueError(f"row {row} is negative")
    letters = ""
    n = row + 1  # bijective base 26: no zero digit, so "Z" is followed by "AA"
    while n:
        n, rem = divmod(n - 1, 26)
        letters = chr(65 + rem) + letters
    return letters


def film_id(row: int, col: int) -> str:
    """The id of the grid position at 0-based ``row``, ``col``: (0, 0) -> "A1", (26, 4) -> "AA5"."""
    return f"{row_letters(row)}{col + 1}"
