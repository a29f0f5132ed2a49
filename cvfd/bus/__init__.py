"""The Zenoh bus: the commands and replies on the wire (:mod:`~cvfd.bus.protocol`) and
the sessions that carry them (:mod:`~cvfd.bus.transport`): the daemon's :class:`Bus`,
and the :class:`BusClient` the monitor, the conveyor (real or simulated) and the
command line use alike. It imports nothing of the pipeline: the daemon sits on top."""

from cvfd.bus.protocol import Command, ProtocolError, parse_command
from cvfd.bus.transport import Bus, BusClient, BusConfig, BusError

__all__ = ["Bus", "BusClient", "BusConfig", "BusError", "Command", "ProtocolError", "parse_command"]
