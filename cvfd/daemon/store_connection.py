"""The store's error and its connection plumbing: :class:`StoreConnection` holds the open
SQLite connection of a :class:`cvfd.daemon.store.Store` (which opens it and sets ``path``,
``_clock`` and ``_conn``) and gives every operation its two ways in: a write transaction
(committed on success, rolled back on any exception) and a read, both turning SQLite's
errors into :class:`StoreError` naming the file.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from cvfd.errors import CvfdError


class StoreError(CvfdError):
    """The store cannot do what was asked: the database file is unusable or too new, a
    record does not exist, or the request would break the store's rules (planting an
    occupied slot, finishing a task twice)."""


class StoreConnection:
    """The connection a :class:`cvfd.daemon.store.Store` owns, and the transaction and read
    every operation goes through (one thread, or several behind one lock)."""

    #: The database file.
    path: Path
    #: Source of timestamps (Unix seconds).
    _clock: Callable[[], float]
    #: The open connection; None once closed.
    _conn: sqlite3.Connection | None

    @property
    def conn(self) -> sqlite3.Connection:
        """The open connection (for diagnostics and tests; write through the methods)."""
        if self._conn is None:
            raise StoreError(f"the store {self.path} is closed")
        return self._conn

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """A write transaction (``BEGIN IMMEDIATE``): committed on success, rolled back
        on any exception; SQLite errors become :class:`StoreError` naming the file."""
        conn = self.conn
        try:
            conn.execute("BEGIN IMMEDIATE")
        except sqlite3.Error as exc:
            raise StoreError(f"the store {self.path} cannot start a write: {exc}") from None
        try:
            yield conn
            conn.execute("COMMIT")
        except BaseException as exc:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            if isinstance(exc, sqlite3.Error):
                raise StoreError(f"the store {self.path} refused a write: {exc}") from None
            raise

    def _read(self, sql: str, params: Sequence[Any] = ()) -> list[tuple]:
        try:
            return self.conn.execute(sql, params).fetchall()
        except sqlite3.Error as exc:
            raise StoreError(f"the store {self.path} cannot be read: {exc}") from None
