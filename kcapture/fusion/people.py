"""Per-person state as arrays: one row per fused person id, so a tick's G people are updated by one
numpy operation each instead of a loop over people.

A `PersonTable` holds named columns (capacity, *shape), each with its fill value; `rows(ids)` gives
each id its row (new ids get a free row, reset to the fill values), `forget(keep)` frees the rows of
the ids not kept. Rows are gathered and scattered with fancy indexing: `table.facing[rows]`.
`rows` and `find` remember the last ids asked and their rows (read-only arrays) until the table
changes: the stages of a tick ask for the same people several times.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Final

import numpy as np

INITIAL_ROWS: Final = 8  # people a table holds before it grows (doubling)


class PersonTable:
    """Columns of per-person state. columns: name -> (shape of one person's value, fill value)."""

    def __init__(self, **columns: tuple[tuple[int, ...], float]):
        self._columns = dict(columns)
        self._row: dict[int, int] = {}
        self._free: list[int] = []
        self._memo: dict[str, tuple[tuple, np.ndarray]] = {}  # rows / find: last ids -> rows
        self.capacity = INITIAL_ROWS
        self._free = list(range(INITIAL_ROWS - 1, -1, -1))
        for name, (shape, fill) in self._columns.items():
            setattr(self, name, np.full((INITIAL_ROWS,) + tuple(shape), fill, np.float64))

    def __contains__(self, person: int) -> bool:
        return person in self._row

    @property
    def ids(self) -> list[int]:
        """The person ids that have a row."""
        return list(self._row)

    def row(self, person: int) -> int | None:
        """The row of `person`, or None."""
        return self._row.get(person)

    def find(self, ids: Iterable[int]) -> np.ndarray:
        """(G,) int rows of ids, -1 for an id without a row (row 0 always exists, so
        `column[np.maximum(rows, 0)]` gathers safely before masking)."""
        key = tuple(ids)
        hit = self._memo.get("find")
        if hit is not None and hit[0] == key:
            return hit[1]
        out = np.array([self._row.get(int(i), -1) for i in key], np.int64)
        out.flags.writeable = False
        self._memo["find"] = (key, out)
        return out

    def rows(self, ids: Iterable[int]) -> np.ndarray:
        """(G,) int rows of ids, giving new ids a fresh row (all columns at their fill value)."""
        key = tuple(ids)
        hit = self._memo.get("rows")
        if hit is not None and hit[0] == key:
            return hit[1]
        out = []
        for person in key:
            person = int(person)
            r = self._row.get(person)
            if r is None:
                r = self._free.pop() if self._free else self._grow()
                self._row[person] = r
                self._memo.clear()
                self.reset(r)
            out.append(r)
        rows = np.array(out, np.int64)
        rows.flags.writeable = False
        self._memo["rows"] = (key, rows)
        return rows

    def reset(self, rows) -> None:
        """Put the columns of rows back to their fill values."""
        for name, (_, fill) in self._columns.items():
            getattr(self, name)[rows] = fill

    def widen(self, name: str, shape: tuple[int, ...]) -> None:
        """Give column `name` a larger per-person shape, the new entries at its fill value."""
        _, fill = self._columns[name]
        old = getattr(self, name)
        new = np.full((self.capacity,) + tuple(shape), fill, np.float64)
        new[tuple(slice(0, n) for n in old.shape)] = old
        setattr(self, name, new)
        self._columns[name] = (tuple(shape), fill)

    def forget(self, keep: set[int]) -> None:
        """Free the rows of the ids not in `keep`."""
        for person in [p for p in self._row if p not in keep]:
            self._free.append(self._row.pop(person))
            self._memo.clear()

    def _grow(self) -> int:
        row = self.capacity
        self.capacity = 2 * self.capacity
        for name, (shape, fill) in self._columns.items():
            old = getattr(self, name)
            new = np.full((self.capacity,) + tuple(shape), fill, np.float64)
            new[: len(old)] = old
            setattr(self, name, new)
        self._free.extend(range(self.capacity - 1, row, -1))
        return row
