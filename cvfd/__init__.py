"""cvfd: the workstation daemon of a containerized vertical farm.

One kinesthetic demonstration per task, generalised to every slot of a grow panel with
the screw geometry of motion (constant-screw segmentation, regions of interest around
the task objects, ScLERP with the Jacobian pseudo-inverse). The README describes the
commands and the layout; docs/ holds the design notes.

Conventions used everywhere in this package:

- one pose type, :class:`pinocchio.SE3`; names carry frames, ``T_a_b`` maps
  coordinates in frame ``b`` to frame ``a`` (``p_a = T_a_b * p_b``);
- SI units: metres, radians, seconds, metres for gripper widths;
- on the wire and in files, a pose is ``position [x, y, z]`` plus
  ``quaternion [qx, qy, qz, qw]``.
"""

__version__ = "0.1.0"
