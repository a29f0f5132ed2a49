"""The sapling tray's pods as the store books them.

A pod is booked as taken before the grasp, so that after a crash its cell is skipped,
never grasped twice; ``tray_refilled`` books them all back. The cells are numbered
``0 .. n_cells - 1`` in the order the arm takes them (``[cell]`` in the configuration
gives their poses).
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from typing import Callable

from cvfd.daemon.store import Store
from cvfd.errors import DataError

#: Store key: the cells whose pod was taken since the last refill (a JSON list).
TRAY_TAKEN = "sapling_tray_taken"
#: What a store from before kept instead: the count of cells taken, in order.
TRAY_NEXT_CELL = "sapling_tray_next_cell"


class SaplingTray:
    """The tray of ``n_cells`` pods, booked in the store ``locked_store()`` yields (the
    daemon's store, under its lock)."""

    def __init__(self, locked_store: Callable[[], AbstractContextManager[Store]], n_cells: int):
        self._locked_store = locked_store
        self.n_cells = n_cells

    def _taken(self, store: Store) -> set[int]:
        taken = store.value(TRAY_TAKEN)
        if taken is None:
            return set(range(min(int(store.value(TRAY_NEXT_CELL, 0)), self.n_cells)))
        return {int(c) for c in taken if isinstance(c, int) and 0 <= c < self.n_cells}

    def cells_left(self) -> list[int]:
        """The cells that still hold a pod, in the tray's order."""
        with self._locked_store() as store:
            taken = self._taken(store)
        return [c for c in range(self.n_cells) if c not in taken]

    def take(self, cell: int) -> None:
        """Book cell ``cell``'s pod as taken; a :class:`~cvfd.errors.DataError` if it was."""
        with self._locked_store() as store:
            taken = self._taken(store)
            if cell in taken:
                raise DataError(f"the pod of sapling-tray cell {cell} was already taken")
            store.set_value(TRAY_TAKEN, sorted(taken | {int(cell)}))

    def put_back(self, cell: int) -> None:
        """Cell ``cell``'s pod was booked but never grasped (its task was refused with
        the fingers still open around it): it is in the tray again."""
        with self._locked_store() as store:
            store.set_value(TRAY_TAKEN, sorted(self._taken(store) - {int(cell)}))

    def take_next(self) -> int | None:
        """Take the first pod left (None when the tray is empty), in one booking: no
        other thread takes the same cell in between."""
        with self._locked_store() as store:
            taken = self._taken(store)
            left = [c for c in range(self.n_cells) if c not in taken]
            if not left:
                return None
            store.set_value(TRAY_TAKEN, sorted(taken | {left[0]}))
        return left[0]

    def refill(self) -> None:
        """Every cell holds a pod again (the farmer refilled the tray)."""
        with self._locked_store() as store:
            store.set_value(TRAY_TAKEN, [])
            store.log_event("tray_refilled", {"cells": self.n_cells})
