"""The calibration target: a ChArUco board, its detection and its pose in the camera.

A ChArUco board is a chessboard whose white squares carry ArUco markers: every inner
chessboard corner is identified by the markers around it, so a partly seen or tilted
board still gives matched 2-D / 3-D points. OpenCV (``cv2.aruco``) generates the
pattern, detects it (``CharucoDetector.detectBoard``: markers, then the corners
between them, refined to sub-pixel) and matches the corners with their board points
(``CharucoBoard.matchImagePoints``); ``cv2.solvePnP`` gives the board's pose.

Board frame (OpenCV's): origin at the outer corner of the first square (the top left
of the printed image), x along the columns (``squares_x``), y along the rows, z into
the board (x cross y), so that a camera facing the board sees it with z forward like
its own. Units: metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pinocchio as pin

from cvfd.errors import ConfigError, PerceptionError
from cvfd.hal.types import CameraIntrinsics

#: A board needs at least this many squares along each side (an inner corner needs
#: markers around it).
MIN_SQUARES = 3
#: Fewest matched corners a pose is estimated from (well above PnP's minimum of 4, so
#: that one bad corner cannot decide the pose).
DEFAULT_MIN_CORNERS = 12


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board (SI units).

    Attributes
    ----------
    squares_x, squares_y : int
        Chessboard squares along the board's x (columns) and y (rows). An odd
        ``squares_y`` keeps the pattern the same in every OpenCV version (see
        ``CharucoBoard.setLegacyPattern``).
    square_m : float
        Side of a chessboard square (m), as printed: measure it on the print.
    marker_m : float
        Side of an ArUco marker inside a white square (m), smaller than ``square_m``.
    dictionary : str
        The ArUco dictionary, a ``cv2.aruco.DICT_*`` name, e.g. ``"DICT_4X4_50"``.
    """

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.030
    marker_m: float = 0.022
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        for name in ("squares_x", "squares_y"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < MIN_SQUARES:
                raise ConfigError(f"board: {name} must be an integer >= {MIN_SQUARES}, got {v!r}")
        if not 0.0 < self.square_m <= 1.0:
            raise ConfigError(f"board: square_m must be in (0, 1] m, got {self.square_m!r}")
        if not 0.0 < self.marker_m < self.square_m:
            raise ConfigError(
                f"board: marker_m must be > 0 and smaller than square_m ({self.square_m} m), got {self.marker_m!r}"
            )
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise ConfigError(
                f"board: unknown ArUco dictionary {self.dictionary!r}; use a cv2.aruco DICT_* name such as DICT_4X4_50"
            )
        markers = (self.squares_x * self.squares_y) // 2
        size = self._dictionary().bytesList.shape[0]
        if markers > size:
            raise ConfigError(
                f"board: {self.squares_x}x{self.squares_y} squares need {markers} markers, "
                f"{self.dictionary} has {size}; use a larger dictionary"
            )

    @classmethod
    def parse(cls, text: str) -> "BoardSpec":
        """A board from ``"COLSxROWS,SQUARE_M,MARKER_M[,DICTIONARY]"``, e.g.
        ``"7x5,0.030,0.022,DICT_4X4_50"``."""
        parts = [p.strip() for p in text.split(",")]
        try:
            cols, rows = (int(v) for v in parts[0].lower().split("x"))
            square, marker = float(parts[1]), float(parts[2])
        except (ValueError, IndexError) as e:
            raise ConfigError(
                f"board {text!r}: expected COLSxROWS,SQUARE_M,MARKER_M[,DICTIONARY], e.g. 7x5,0.030,0.022,DICT_4X4_50"
            ) from e
        if len(parts) > 4:
            raise ConfigError(f"board {text!r}: too many fields; expected COLSxROWS,SQUARE_M,MARKER_M[,DICTIONARY]")
        return cls(cols, rows, square, marker, *parts[3:4])

    def __str__(self) -> str:
        return f"{self.squares_x}x{self.squares_y},{self.square_m:g},{self.marker_m:g},{self.dictionary}"

    def _dictionary(self) -> cv2.aruco.Dictionary:
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board object."""
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, self._dictionary()
        )

    @property
    def size_m(self) -> tuple[float, float]:
        """Width (along x) and height (along y) of the chessboard (m)."""
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    @property
    def n_corners(self) -> int:
        """Number of inner corners: the points a full view gives."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def centre_board_m(self) -> np.ndarray:
        """(3,) the board's centre in the board frame (m)."""
        w, h = self.size_m
        return np.array([w / 2, h / 2, 0.0])

    def image(self, square_px: int, margin_px: int) -> np.ndarray:
        """The printable pattern, (H, W) uint8 grey, ``square_px`` pixels a square, a white
        margin of ``margin_px`` around it: pixel ``(row, col)`` covers board points
        ``x in [(col - margin_px) s, (col + 1 - margin_px) s]`` (likewise y with row),
        ``s = square_m / square_px``."""
        w = self.squares_x * square_px + 2 * margin_px
        h = self.squares_y * square_px + 2 * margin_px
        return self.cv_board().generateImage((w, h), marginSize=margin_px, borderBits=1)


@dataclass(frozen=True)
class BoardObservation:
    """The board in one image.

    Attributes
    ----------
    T_cam_board : pin.SE3
        The board frame in the camera (OpenCV) frame, from PnP.
    image_points_px : ndarray (N, 2)
        The detected corners ``[u, v]`` (px, pixel centres at integers).
    board_points_m : ndarray (N, 3)
        The same corners in the board frame (m; z = 0).
    reprojection_rms_px : float
        RMS distance between the detected corners and the board points projected
        with ``T_cam_board`` (px): how well one rigid pose explains the image.
    """

    T_cam_board: pin.SE3
    image_points_px: np.ndarray
    board_points_m: np.ndarray
    reprojection_rms_px: float

    @property
    def n_corners(self) -> int:
        return len(self.image_points_px)


def project_points(intrinsics: CameraIntrinsics, T_cam_board: pin.SE3, board_points_m: np.ndarray) -> np.ndarray:
    """(N, 2) pixels ``[u, v]`` of board points (N, 3) m seen with ``T_cam_board``,
    with the intrinsics' distortion."""
    rvec, _ = cv2.Rodrigues(T_cam_board.rotation)
    uv, _ = cv2.projectPoints(
        np.asarray(board_points_m, dtype=np.float64).reshape(-1, 1, 3),
        rvec,
        T_cam_board.translation.reshape(3, 1),
        intrinsics.K,
        np.asarray(intrinsics.distortion, dtype=np.float64),
    )
    return uv.reshape(-1, 2)


class BoardDetector:
    """Finds a :class:`BoardSpec` board in colour images of one camera."""

    def __init__(self, board: BoardSpec, intrinsics: CameraIntrinsics, min_corners: int = DEFAULT_MIN_CORNERS):
        if min_corners < 4 or min_corners > board.n_corners:
            raise ConfigError(
                f"board detection: min_corners must be within 4..{board.n_corners} (the board's "
                f"inner corners), got {min_corners}"
            )
        self.board = board
        self.intrinsics = intrinsics
        self.min_corners = min_corners
        self._cv_board = board.cv_board()
        self._distortion = np.asarray(intrinsics.distortion, dtype=np.float64)
        charuco = cv2.aruco.CharucoParameters()
        # With the intrinsics, corners between markers are found from an approximate pose
        # rather than from local homographies (steadier at steep views).
        charuco.cameraMatrix = intrinsics.K
        charuco.distCoeffs = self._distortion
        self._detector = cv2.aruco.CharucoDetector(self._cv_board, charuco)

    def detect(self, color: np.ndarray) -> BoardObservation:
        """The board in ``color`` (H, W, 3) uint8 RGB; raises :class:`PerceptionError`
        if fewer than ``min_corners`` corners are found, or they all lie on a line."""
        color = np.asarray(color)
        if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
            raise PerceptionError(
                f"board detection: expected an (H, W, 3) uint8 RGB image, got {color.shape} {color.dtype}"
            )
        grey = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
        corners, ids, _, marker_ids = self._detector.detectBoard(grey)
        n = 0 if ids is None else len(ids)
        if n < self.min_corners:
            markers = 0 if marker_ids is None else len(marker_ids)
            raise PerceptionError(
                f"calibration board {self.board}: {n} corner(s) found ({markers} marker(s)), at least "
                f"{self.min_corners} needed; check that the whole board is in view, evenly lit, flat, and that "
                "its spec (squares, sizes, dictionary) matches the print"
            )
        if self._cv_board.checkCharucoCornersCollinear(ids):
            raise PerceptionError(f"calibration board: the {n} corners found lie on one line; no pose from them")
        # cv2's stubs take detectedCorners as a sequence of arrays only; ChArUco corners are one (N, 1, 2) array.
        board_points, image_points = self._cv_board.matchImagePoints(corners, ids)  # type: ignore[call-overload]
        board_points = board_points.reshape(-1, 3).astype(np.float64)
        image_points = image_points.reshape(-1, 2).astype(np.float64)
        # IPPE: the closed-form pose of a plane (no initial guess), then Levenberg-Marquardt.
        ok, rvec, tvec = cv2.solvePnP(
            board_points, image_points, self.intrinsics.K, self._distortion, flags=cv2.SOLVEPNP_IPPE
        )
        if not ok:
            raise PerceptionError("calibration board: no pose fits the corners found (PnP failed)")
        rvec, tvec = cv2.solvePnPRefineLM(board_points, image_points, self.intrinsics.K, self._distortion, rvec, tvec)
        R, _ = cv2.Rodrigues(rvec)
        T_cam_board = pin.SE3(R, tvec.reshape(3))
        residual = project_points(self.intrinsics, T_cam_board, board_points) - image_points
        rms = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
        return BoardObservation(T_cam_board, image_points, board_points, rms)
