"""The calibration board (formats.md section 2) and its OpenCV objects."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from kcapture.formats.fileio import Keys, load_yaml_mapping, write_yaml

BOARD_TYPES = ("charuco", "chessboard")
_KEYS = {"type", "squares_x", "squares_y", "square_length", "marker_length", "dictionary",
         "legacy_pattern"}


@dataclass(frozen=True)
class Board:
    """A ChArUco board or a chessboard. Lengths in metres; `squares_x` along the board's x axis."""

    type: str = "charuco"
    squares_x: int = 7
    squares_y: int = 5
    square_length: float = 0.040
    marker_length: float = 0.030
    dictionary: str = "DICT_5X5_100"
    legacy_pattern: bool = False

    @property
    def inner_corners(self) -> tuple[int, int]:
        """Inner corners (nx, ny), which are the ChArUco corners of a ChArUco board."""
        return self.squares_x - 1, self.squares_y - 1

    @property
    def n_corners(self) -> int:
        nx, ny = self.inner_corners
        return nx * ny

    @property
    def size_m(self) -> tuple[float, float]:
        """Physical size (width along x, height along y) in metres."""
        return self.squares_x * self.square_length, self.squares_y * self.square_length

    def corner_points(self) -> np.ndarray:
        """(n_corners, 3) inner-corner positions in the board frame, in OpenCV's id order.

        OpenCV numbers ChArUco corners row by row along x, starting at (square, square, 0).
        """
        nx, ny = self.inner_corners
        gx, gy = np.meshgrid(np.arange(1, nx + 1), np.arange(1, ny + 1))
        pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(nx * ny)], axis=1)
        return pts * self.square_length

    def to_dict(self) -> dict:
        d = asdict(self)
        if self.type == "chessboard":
            for key in ("marker_length", "dictionary", "legacy_pattern"):
                d.pop(key)
        return d

    @classmethod
    def from_dict(cls, data: dict, where: str = "board.yaml:") -> Board:
        k = Keys(data, where, allowed=_KEYS)
        board_type = k.string("type", default="charuco", choices=BOARD_TYPES)
        sx, sy = k.integer("squares_x", minimum=2), k.integer("squares_y", minimum=2)
        square = k.number("square_length", positive=True)
        if board_type == "chessboard":
            return cls("chessboard", sx, sy, square, 0.0, "", False)
        marker = k.number("marker_length", positive=True)
        if marker >= square:
            raise k.error("marker_length", f"must be smaller than square_length ({square}), got {marker}")
        dictionary = k.string("dictionary")
        _check_dictionary(dictionary, k)
        return cls("charuco", sx, sy, square, marker, dictionary, k.boolean("legacy_pattern", False))

    def cv_dictionary(self):
        import cv2

        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def cv_board(self):
        """The `cv2.aruco.CharucoBoard` of this board (charuco only)."""
        import cv2

        if self.type != "charuco":
            raise ValueError(f"a {self.type} board has no ChArUco object")
        board = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_length,
                                       self.marker_length, self.cv_dictionary())
        board.setLegacyPattern(self.legacy_pattern)
        return board


def _check_dictionary(name: str, k: Keys) -> None:
    if not name.startswith("DICT_"):
        raise k.error("dictionary", f"expected an OpenCV dictionary name such as DICT_5X5_100, got {name!r}")
    import cv2

    if not hasattr(cv2.aruco, name):
        raise k.error("dictionary", f"unknown OpenCV ArUco dictionary {name!r}")


def read_board(path: str | os.PathLike) -> Board:
    """Read `board.yaml`; a wrong or unknown key raises FormatError naming the file and key."""
    return Board.from_dict(load_yaml_mapping(path), f"{Path(path).name}:")


def write_board(path: str | os.PathLike, board: Board) -> None:
    write_yaml(path, board.to_dict())


__all__ = ["Board", "read_board", "write_board"]
