"""Type stubs of the compiled core (``rust/python.rs``), written by hand.

Calibrations cross as a dict ``{"K1", "D1", "K2", "D2", "R", "T": float64 arrays,
"image_width", "image_height": int}``; parameters as ``{name: float}`` (see
``default_params()``); anchors as ``(u_left, v_left, u_right, v_right)`` px of marker 1.
"""

from os import PathLike
from typing import Any, Self, final

import numpy as np
import numpy.typing as npt

__all__ = [
    "core_version",
    "McDropoutMlp",
    "default_params",
    "status_names",
    "reason_names",
    "source_names",
    "fit_colour",
    "check_params",
    "extract_chunk",
    "extract_images",
    "estimate_anchors",
    "analyze_pair_bytes",
    "segment_image",
    "order_chain",
    "undistort_points",
    "project_points",
    "triangulate_points",
    "decode_image",
    "decode_only",
    "image_size",
]

_Calib = dict[str, Any]
_Params = dict[str, float] | None
_Anchors = tuple[float, float, float, float]
_Path = str | PathLike[str]

def core_version() -> str: ...
def default_params() -> dict[str, float]: ...
def status_names() -> list[str]: ...
def reason_names() -> list[str]: ...
def source_names() -> list[str]: ...
def fit_colour(
    left: list[_Path],
    right: list[_Path],
    params: _Params = None,
    hue: float | None = None,
    num_threads: int = 0,
) -> dict[str, Any] | None:
    """The learned colour model ``{"left": cam, "right": cam}`` (gains, thresholds, stats)."""

def check_params(params: _Params = None) -> None: ...
def extract_chunk(
    left: list[_Path | None],
    right: list[_Path | None],
    calib: _Calib,
    params: _Params,
    anchors: _Anchors,
    num_threads: int = 0,
    colour: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Frame columns (status, reason: uint8 codes; n_left, n_right, n_outliers: int32;
    max_reproj_err: float64 px; detail: list[str]) and marker columns (frame_index: int64 into
    the chunk; marker: int32; x, y, z: mm; u_left, v_left, u_right, v_right, reproj_err: px;
    marker_status: uint8, 1 = substituted)."""

def extract_images(
    left: list[npt.NDArray[np.uint8]],
    right: list[npt.NDArray[np.uint8]],
    calib: _Calib,
    params: _Params,
    anchors: _Anchors,
    num_threads: int = 0,
    colour: dict[str, Any] | None = None,
) -> dict[str, Any]: ...
def estimate_anchors(
    left: list[_Path],
    right: list[_Path],
    calib: _Calib,
    params: _Params = None,
    num_threads: int = 0,
    colour: dict[str, Any] | None = None,
) -> dict[str, Any] | None: ...
def analyze_pair_bytes(
    left: bytes | None,
    right: bytes | None,
    calib: _Calib,
    params: _Params,
    anchors: _Anchors,
    colour: dict[str, Any] | None = None,
) -> dict[str, Any]: ...
def segment_image(
    image: npt.NDArray[np.uint8],
    params: _Params = None,
    colour: dict[str, Any] | None = None,
    camera: int = 0,
) -> dict[str, Any]: ...
def order_chain(
    points: npt.NDArray[np.float64], anchor: tuple[float, float], params: _Params = None
) -> npt.NDArray[np.int64] | None: ...
def undistort_points(
    points: npt.NDArray[np.float64],
    k: npt.NDArray[np.float64],
    d: npt.NDArray[np.float64],
    iters: int = 20,
) -> npt.NDArray[np.float64]: ...
def project_points(
    points: npt.NDArray[np.float64],
    k: npt.NDArray[np.float64],
    d: npt.NDArray[np.float64],
    r: npt.NDArray[np.float64],
    t: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]: ...
def triangulate_points(
    p1: npt.NDArray[np.float64],
    p2: npt.NDArray[np.float64],
    x1: npt.NDArray[np.float64],
    x2: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]: ...
def decode_image(data: bytes) -> npt.NDArray[np.uint8]: ...
def decode_only(paths: list[_Path], num_threads: int = 0) -> int: ...
def image_size(path: _Path) -> tuple[int, int]: ...

# MC-dropout kernel (see rust/mc_dropout.rs), used by the shape network.
@final
class McDropoutMlp:
    def __new__(
        cls,
        weights: list[npt.NDArray[np.float32]],
        biases: list[npt.NDArray[np.float32]],
        p: float,
    ) -> Self: ...
    def run(
        self, x: npt.NDArray[np.float32], k: int, seed: int, num_threads: int
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]: ...
    @property
    def p_effective(self) -> float: ...
