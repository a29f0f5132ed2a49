"""A printed ChArUco calibration board on a flat plate, for the simulated cell.

The plate is a thin box whose front face carries the board's pattern as a texture
(:class:`PlanarTexture`): the simulated camera looks the albedo up at each ray's hit
point (:mod:`sim_backend.camera`), so the board appears with the camera's usual
shading and noise. The pattern is the one OpenCV prints for the same
:class:`cvfd.calibration.target.BoardSpec`, so what cvfd detects is what was placed.

Frames: the plate's object frame is the board frame (OpenCV's: origin at the outer
corner of the first square, x along the columns, y along the rows, z into the board);
the printed face is its z = 0 plane, the plate extends to z = ``thickness_m``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pinocchio as pin
import trimesh

from cvfd.calibration.target import BoardSpec
from sim_backend.world import World, WorldObject

#: Name and kind of the board's object in the world.
BOARD_NAME = "calibration_board"
BOARD_KIND = "calibration_board"
#: The plate's colour off the printed face (its sides): white, like the paper.
PLATE_COLOUR = (0.92, 0.92, 0.92)

#: Texels per chessboard square of the texture (0.2 mm texels for 30 mm squares: far
#: finer than a camera pixel at calibration distances, about 0.6 mm at 0.35 m).
TEXTURE_SQUARE_PX = 150
#: Albedo of the print's black and white (a matte print is neither 0 nor 1).
PRINT_BLACK = 0.06
PRINT_WHITE = 0.92
#: Blur of the print as the camera sees it (m, Gaussian sigma): the lens and the pixel's
#: footprint at calibration distances, which a one-ray-per-pixel render does not have.
IMAGE_BLUR_M = 0.0005
#: Points within this of the face plane (m) lie on the printed face.
FACE_TOLERANCE_M = 0.0005


@dataclass(frozen=True)
class PlanarTexture:
    """An albedo image on the z = 0 plane of an object's frame.

    ``albedo`` (H, W) float32 in [0, 1] (grey); texel ``(row, col)`` covers
    ``x in [x0 + col * texel_m, x0 + (col + 1) * texel_m]``, likewise y with row and
    ``y0``, where ``(x0, y0) = origin_m``. Sampled bilinearly; points off the plane or
    outside the image keep the object's colour."""

    albedo: np.ndarray
    texel_m: float
    origin_m: tuple[float, float]

    def albedo_at(self, points_obj_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For points (N, 3) in the object frame (m): which lie on the textured face,
        (N,) bool, and their albedo (M, 3) float32 RGB, M = that count."""
        p = np.asarray(points_obj_m, dtype=np.float32).reshape(-1, 3)
        h, w = self.albedo.shape
        # cv2.remap puts texel centres at integer coordinates.
        u = (p[:, 0] - np.float32(self.origin_m[0])) / np.float32(self.texel_m) - np.float32(0.5)
        v = (p[:, 1] - np.float32(self.origin_m[1])) / np.float32(self.texel_m) - np.float32(0.5)
        on = (np.abs(p[:, 2]) <= FACE_TOLERANCE_M) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
        if not on.any():
            return on, np.zeros((0, 3), dtype=np.float32)
        return on, np.repeat(_sample_bilinear(self.albedo, u[on], v[on])[:, None], 3, axis=1)


#: cv2.remap takes maps of fewer than 2**15 rows and columns: points go in rows this long.
_REMAP_ROW = 1024


def _sample_bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N,) float32 values of ``image`` (H, W) float32 at (N,) texel coordinates
    ``u`` (column), ``v`` (row), centres at integers, bilinear."""
    n = len(u)
    rows = -(-n // _REMAP_ROW)
    maps = []
    for c in (u, v):
        m = np.zeros(rows * _REMAP_ROW, dtype=np.float32)
        m[:n] = c
        maps.append(m.reshape(rows, _REMAP_ROW))
    return cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(-1)[:n]


def board_texture(board: BoardSpec, margin_squares: float = 1.0) -> PlanarTexture:
    """The board's print with a white margin of ``margin_squares`` squares, as a
    texture in the board frame."""
    margin_px = int(round(margin_squares * TEXTURE_SQUARE_PX))
    image = board.image(TEXTURE_SQUARE_PX, margin_px).astype(np.float32) / np.float32(255.0)
    texel_m = board.square_m / TEXTURE_SQUARE_PX
    albedo: np.ndarray = PRINT_BLACK + (PRINT_WHITE - PRINT_BLACK) * image
    albedo = cv2.GaussianBlur(albedo, (0, 0), IMAGE_BLUR_M / texel_m)
    return PlanarTexture(albedo.astype(np.float32), texel_m, (-margin_px * texel_m, -margin_px * texel_m))


#: A printed board on a stiff plate (m).
DEFAULT_THICKNESS_M = 0.005


def board_plate(
    board: BoardSpec,
    T_base_board: pin.SE3,
    thickness_m: float = DEFAULT_THICKNESS_M,
    margin_squares: float = 1.0,
    name: str = BOARD_NAME,
) -> WorldObject:
    """The plate carrying ``board`` at ``T_base_board`` (its printed face towards the
    board frame's -z), ``margin_squares`` of white around the pattern; ``name``: the
    world object's name (the calibration board's by default)."""
    texture = board_texture(board, margin_squares)
    w, h = board.size_m
    m = margin_squares * board.square_m
    mesh = trimesh.creation.box(extents=(w + 2 * m, h + 2 * m, thickness_m))
    mesh.apply_translation((w / 2, h / 2, thickness_m / 2))
    return WorldObject(name, BOARD_KIND, mesh, pin.SE3(T_base_board), PLATE_COLOUR, collides=True, texture=texture)


#: Where the simulated cell's board lies: face up on a block standing on the table
#: between the robot and the panel, the centre of its face at this point of the base
#: frame (m). Raised, so that the arm reaches the views tilted towards the robot without
#: folding the elbow to its limit; far enough from the panel for the views tilted
#: towards it.
SIM_BOARD_CENTRE_M = (0.35, 0.0, 0.15)
#: The board's x along the base's y (rad about the vertical).
SIM_BOARD_YAW_RAD = np.pi / 2


def sim_board_pose(board: BoardSpec, centre_base_m=SIM_BOARD_CENTRE_M, yaw_rad: float = SIM_BOARD_YAW_RAD) -> pin.SE3:
    """``T_base_board`` of a board lying face up (board z pointing down) with its centre
    at ``centre_base_m`` (3,) m, its x turned ``yaw_rad`` from the base's x."""
    face_up = pin.utils.rotate("z", yaw_rad) @ pin.utils.rotate("x", np.pi)
    return pin.SE3(face_up, np.asarray(centre_base_m, dtype=float) - face_up @ board.centre_board_m)


def add_calibration_board(
    world: World, board: BoardSpec, T_base_board: pin.SE3 | None = None, thickness_m: float | None = None
) -> pin.SE3:
    """Put ``board`` into ``world`` on a plate ``thickness_m`` thick (default: the
    :func:`sim_board_pose` on a block down to the table, ``SIM_BOARD_CENTRE_M``'s
    height); returns its ``T_base_board``. Ground truth of the simulation: cvfd finds
    the board itself."""
    if T_base_board is None:
        T_base_board = sim_board_pose(board)
        thickness_m = SIM_BOARD_CENTRE_M[2] if thickness_m is None else thickness_m
    world.add(board_plate(board, T_base_board, DEFAULT_THICKNESS_M if thickness_m is None else thickness_m))
    return pin.SE3(T_base_board)
