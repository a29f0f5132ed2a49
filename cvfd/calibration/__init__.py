"""Calibration of the cell: the wrist camera's hand-eye transform from views of a ChArUco board.

A pipeline-side package: it sees the cell only through the HAL (joint states,
images) and never imports the simulator. Entry point: ``cvfd calibrate hand-eye``
(:mod:`cvfd.cli.calibrate`).
"""
