"""What cvfd knows of the cell without looking: the grow panel's spec (tubes, slots,
collars; :mod:`~cvfd.cell.panel`) and the furniture around the robot (trays, pods,
table; :mod:`~cvfd.cell.layout`). The one description that planning, the daemon, the
bench and the simulator all read; it imports nothing of cvfd but its errors."""

from cvfd.cell.layout import CellLayout
from cvfd.cell.panel import PanelSpec, SlotId, TubeSpec, load_panel_spec

__all__ = ["CellLayout", "PanelSpec", "SlotId", "TubeSpec", "load_panel_spec"]
