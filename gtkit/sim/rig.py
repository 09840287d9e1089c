"""The true geometry of the simulated test bench: two cameras 30 cm above a table.

Frames:

* **bench frame** (mm): origin at the CDM base (marker 1 sits at s = 0 on the centreline),
  ``+y`` along the straight CDM (base to tip), ``+x`` to the CDM's right as seen from the
  cameras, ``+z`` up toward the cameras. The CDM bends in the bench plane ``z = 0`` (its
  centreline lies at ``z = tube radius`` above the table top, see :data:`TUBE_AXIS_HEIGHT_MM`).
* **rig frame**: midway between the two optical centres, z along the mean viewing direction.
* **left camera frame** (mm): OpenCV convention, the frame every gtkit output uses.

:func:`make_rig` draws a realistic, slightly convergent pair (12-16 mm lenses on 4.65 um pixels
give f of about 2000-2600 px; 60-120 mm baseline; a few degrees of toe-in; mild barrel
distortion), see ``shared/rig-model.md``. The draw is seeded and tiny perturbations of every
angle make the extrinsics non-trivial, as a real bench is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import StereoCalib

IMAGE_SIZE = (1024, 768)  # (width, height) px
TUBE_AXIS_HEIGHT_MM = 3.0  # the 6 mm tube lies on the table, its axis 3 mm above it


def rotation(axis: str, angle_rad: float) -> np.ndarray:
    """Right-handed rotation matrix about a principal axis, ``(3, 3)``."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    raise ValueError(axis)


@dataclass(frozen=True)
class BenchRig:
    """True stereo calibration plus where the bench sits in the left camera frame.

    Attributes:
        calib: the true :class:`~gtkit.camera.StereoCalib` (written as ``truth/stereo.yaml``).
        bench_R: ``(3, 3)`` rotation bench -> left camera.
        bench_t: ``(3,)`` mm, the bench origin (CDM base) in the left camera frame.
    """

    calib: StereoCalib
    bench_R: np.ndarray
    bench_t: np.ndarray

    def bench_to_left(self, points_bench: np.ndarray) -> np.ndarray:
        """Map ``(..., 3)`` bench points (mm) into the left camera frame (mm)."""
        p = np.asarray(points_bench, dtype=np.float64)
        return p @ self.bench_R.T + self.bench_t

    def left_to_bench(self, points_left: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`bench_to_left`, ``(..., 3)`` mm."""
        p = np.asarray(points_left, dtype=np.float64)
        return (p - self.bench_t) @ self.bench_R

    def camera_centre_bench(self, which: str) -> np.ndarray:
        """Optical centre of a camera in the bench frame, ``(3,)`` mm."""
        if which == "left":
            c_left = np.zeros(3)
        else:
            c_left = -self.calib.R.T @ self.calib.T
        return self.left_to_bench(c_left)


def make_rig(
    seed: int = 0,
    *,
    focal_px: float | None = None,
    baseline_mm: float | None = None,
    height_mm: float = 300.0,
) -> BenchRig:
    """Draw a realistic stereo bench.

    Args:
        seed: seeds every draw (same seed -> same rig).
        focal_px: focal length in px (default: drawn in 2200-2450 px).
        baseline_mm: distance between optical centres (default: drawn in 70-100 mm).
        height_mm: height of the cameras above the CDM's plane (the paper: 30 cm).
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x51A]))
    w, h = IMAGE_SIZE
    f = float(focal_px if focal_px is not None else rng.uniform(2200.0, 2450.0))
    b = float(baseline_mm if baseline_mm is not None else rng.uniform(70.0, 100.0))

    def intrinsics() -> tuple[np.ndarray, np.ndarray]:
        fx = f * (1.0 + rng.normal(0.0, 0.01))
        fy = fx * (1.0 + rng.normal(0.0, 0.001))  # near-square pixels
        cx = w / 2.0 + rng.normal(0.0, 6.0)
        cy = h / 2.0 + rng.normal(0.0, 6.0)
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        # Mild barrel distortion of a 12-16 mm machine-vision lens; k3 = 0 as most 5-term
        # calibrations of such lenses end up.
        D = np.array(
            [
                rng.uniform(-0.16, -0.08),
                rng.uniform(0.05, 0.25),
                rng.normal(0.0, 2e-4),
                rng.normal(0.0, 2e-4),
                0.0,
            ]
        )
        return K, D

    K1, D1 = intrinsics()
    K2, D2 = intrinsics()

    # Both cameras toed in toward a point at the working distance: "slight convergence".
    toe = np.arctan2(b / 2.0, height_mm) * rng.uniform(0.6, 0.9)

    def cam_pose(sign: float) -> tuple[np.ndarray, np.ndarray]:
        # R_rc: camera -> rig; camera centre in rig frame.
        jitter = rotation("x", rng.normal(0, 0.004)) @ rotation("z", rng.normal(0, 0.004))
        R_rc = rotation("y", -sign * toe) @ jitter
        centre = np.array([sign * b / 2.0, rng.normal(0, 0.3), rng.normal(0, 0.3)])
        return R_rc, centre

    Rl, Cl = cam_pose(-1.0)
    Rr, Cr = cam_pose(+1.0)
    # X_cam = R_rc^T (X_rig - C);  X_right = R X_left + T
    R = Rr.T @ Rl
    T = Rr.T @ (Cl - Cr)
    calib = StereoCalib(image_size=IMAGE_SIZE, K1=K1, D1=D1, K2=K2, D2=D2, R=R, T=T)

    # Bench: cameras look down (rig z = down to the table). Bench x -> rig x, bench y -> rig -y
    # would mirror; keep right-handed: bench (x, y, z) -> rig (x, -y, -z) is a rotation by pi about x.
    R_rig_bench = (
        rotation("x", np.pi)
        @ rotation("z", rng.normal(0, 0.02))
        @ rotation("x", rng.normal(0, 0.01))
        @ rotation("y", rng.normal(0, 0.01))
    )
    # Put the CDM's middle (s = 17.5 mm) on the rig axis at the working distance.
    mid_bench = np.array([0.0, 17.5, 0.0])
    origin_rig = (
        np.array([rng.normal(0, 1.0), rng.normal(0, 1.0), height_mm]) - R_rig_bench @ mid_bench
    )
    bench_R = Rl.T @ R_rig_bench
    bench_t = Rl.T @ (origin_rig - Cl)
    return BenchRig(calib=calib, bench_R=bench_R, bench_t=bench_t)
