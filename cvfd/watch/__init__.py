"""Watching workstations over Zenoh (``cvfd monitor`` and ``cvfd web``): the status
model (:mod:`~cvfd.watch.board`) and the session that feeds it (:mod:`~cvfd.watch.session`)."""

from cvfd.watch.board import Health, Row, StatusBoard
from cvfd.watch.session import Monitor, MonitorConfig

__all__ = ["Health", "Monitor", "MonitorConfig", "Row", "StatusBoard"]
