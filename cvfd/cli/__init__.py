"""The ``cvfd`` command line: :func:`main` parses the arguments and runs the command.

One module per family of commands: :mod:`~cvfd.cli.main` (the parser; demo, plan,
config, sim, perceive), :mod:`~cvfd.cli.bench`, :mod:`~cvfd.cli.daemon` (run, teach,
demo list/show/activate, panel check, slot, monitor), :mod:`~cvfd.cli.calibrate`,
:mod:`~cvfd.cli.doctor`, :mod:`~cvfd.cli.sim` (the main job), :mod:`~cvfd.cli.monitor`
(the farmer's terminal view); :mod:`~cvfd.cli.args` holds what they share.
"""

from cvfd.cli.args import EXIT_ERROR
from cvfd.cli.main import build_parser, main

__all__ = ["EXIT_ERROR", "build_parser", "main"]
