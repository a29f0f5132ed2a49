"""The cvfd workstation daemon: the :class:`Workstation` (lifecycle, threads, commands,
jobs, teach sessions) on its :class:`WorkstationMachine`, with its persistent
:class:`Store`, configured by one :class:`CvfdConfig`.

The names are imported when first used (PEP 562): ``python -m cvfd.daemon.machine``
runs the module itself, not a copy imported with the package.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cvfd.daemon.machine import StateError, WorkstationMachine
    from cvfd.daemon.settings import CvfdConfig
    from cvfd.daemon.store import Store, StoreError
    from cvfd.daemon.workstation import Workstation

_WHERE = {
    "CvfdConfig": "cvfd.daemon.settings",
    "StateError": "cvfd.daemon.machine",
    "Store": "cvfd.daemon.store",
    "StoreError": "cvfd.daemon.store",
    "Workstation": "cvfd.daemon.workstation",
    "WorkstationMachine": "cvfd.daemon.machine",
}

__all__ = ["CvfdConfig", "StateError", "Store", "StoreError", "Workstation", "WorkstationMachine"]


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'cvfd.daemon' has no attribute {name!r}")
