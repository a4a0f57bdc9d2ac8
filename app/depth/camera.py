"""The camera a depth frame comes from, and where it sits on the robot.

Conventions (``docs/depth.md``): the camera frame is OpenCV's, x right and y down in the image, z
along the optical axis away from the camera, in metres. A depth image aligned with the colour
frame holds, at each pixel, z of the surface seen there (not the distance along the ray), as
RealSense, Azure Kinect, ZED and OAK-D write them. The intrinsics are the colour frame's (the
depth is aligned to it): fx, fy, cx, cy in pixels, and optionally OpenCV's Brown–Conrady
coefficients (k1, k2, p1, p2[, k3]). The transform, optional, maps camera coordinates to the
robot's base frame: a 4 × 4 rigid matrix ``[[R, t], [0, 0, 0, 1]]``, so that ``X_robot = R X_camera
+ t``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.errors import InvalidInput

Array = npt.NDArray[np.float64]
FOCAL_SHARE = (0.05, 50.0)  # a focal length, in units of the frame's longer side: 170° to 1°
MAX_TRANSLATION_M = 1000.0
RIGID_TOLERANCE = 1e-3  # |RᵀR − I| and |det R − 1| a transform may be off by (float32 round trips)


def _finite(values: Sequence[float], what: str) -> list[float]:
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise InvalidInput(f"{what} must be finite numbers", code="invalid_camera")
        out.append(float(v))
    return out


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera with optional Brown–Conrady distortion, for a frame of ``width`` ×
    ``height`` pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()

    @staticmethod
    def checked(
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        width: int,
        height: int,
        distortion: Sequence[float] = (),
    ) -> Intrinsics:
        """The intrinsics, or a 422 (``invalid_camera``) saying what is wrong with them."""
        fx, fy, cx, cy = _finite([fx, fy, cx, cy], "the intrinsics fx, fy, cx, cy")
        dist = tuple(_finite(list(distortion), "the distortion coefficients"))
        side = max(width, height)
        if not all(FOCAL_SHARE[0] * side <= f <= FOCAL_SHARE[1] * side for f in (fx, fy)):
            raise InvalidInput(
                f"the focal lengths fx and fy must be {FOCAL_SHARE[0]:g} to {FOCAL_SHARE[1]:g} "
                f"times the frame's longer side ({side} px: {FOCAL_SHARE[0] * side:g} to "
                f"{FOCAL_SHARE[1] * side:g}), a field of view of about 170 to 1 degrees; they "
                "are in pixels",
                code="invalid_camera",
            )
        if not (0 <= cx < width and 0 <= cy < height):
            raise InvalidInput(
                f"the principal point ({cx:g}, {cy:g}) lies outside the {width} x {height} frame",
                code="invalid_camera",
            )
        if len(dist) not in (0, 4, 5):
            raise InvalidInput(
                "distortion takes 4 or 5 coefficients (k1, k2, p1, p2[, k3], OpenCV's order)",
                code="invalid_camera",
            )
        if any(abs(d) > 100 for d in dist):
            raise InvalidInput("a distortion coefficient is over 100", code="invalid_camera")
        return Intrinsics(fx, fy, cx, cy, width, height, dist)

    @property
    def matrix(self) -> Array:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    def normalized(self, px: npt.ArrayLike) -> Array:
        """Pixels (N, 2) to undistorted normalized image coordinates (x/z, y/z)."""
        p = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        if not self.distortion:
            return np.stack([(p[:, 0] - self.cx) / self.fx, (p[:, 1] - self.cy) / self.fy], 1)
        import cv2

        out = cv2.undistortPoints(
            p.reshape(-1, 1, 2), self.matrix, np.asarray(self.distortion, np.float64)
        )
        return np.asarray(out.reshape(-1, 2), dtype=np.float64)

    def unproject(self, px: npt.ArrayLike, z: npt.ArrayLike) -> Array:
        """Pixels (N, 2) at depths z (N,) to camera points (N, 3)."""
        q = self.normalized(px)
        zz = np.asarray(z, dtype=np.float64).reshape(-1)
        return np.stack([q[:, 0] * zz, q[:, 1] * zz, zz], 1)

    def project(self, points: npt.ArrayLike) -> Array:
        """Camera points (N, 3), in front of the camera, to pixels (N, 2)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
        if self.distortion:
            k1, k2, p1, p2, *rest = self.distortion
            k3 = rest[0] if rest else 0.0
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
            x, y = (
                x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y,
            )
        return np.stack([self.fx * x + self.cx, self.fy * y + self.cy], 1)


@dataclass(frozen=True)
class Transform:
    """A rigid transform, camera → robot base."""

    rotation: Array  # (3, 3)
    translation: Array  # (3,)

    @staticmethod
    def checked(matrix: object) -> Transform:
        """The 4 × 4 matrix (rows), or a 422 (``invalid_camera``) saying why it is not rigid."""
        try:
            m = np.asarray(matrix, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInput(
                "to_robot must be a 4 x 4 matrix of numbers", code="invalid_camera"
            ) from exc
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise InvalidInput("to_robot must be a 4 x 4 matrix of finite numbers",
                               code="invalid_camera")  # fmt: skip
        if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
            raise InvalidInput("to_robot's last row must be [0, 0, 0, 1]", code="invalid_camera")
        r = m[:3, :3]
        if (
            np.abs(r.T @ r - np.eye(3)).max() > RIGID_TOLERANCE
            or abs(np.linalg.det(r) - 1) > RIGID_TOLERANCE
        ):
            raise InvalidInput(
                "to_robot is not a rigid transform: its rotation part must be orthonormal with "
                "determinant +1 (no scale, shear or reflection)",
                code="invalid_camera",
            )
        if np.abs(m[:3, 3]).max() > MAX_TRANSLATION_M:
            raise InvalidInput(
                f"to_robot's translation is over {MAX_TRANSLATION_M:g} m: it is in metres",
                code="invalid_camera",
            )
        return Transform(r.copy(), m[:3, 3].copy())

    def points(self, p: npt.ArrayLike) -> Array:
        return np.asarray(np.asarray(p, np.float64) @ self.rotation.T + self.translation)

    def directions(self, d: npt.ArrayLike) -> Array:
        return np.asarray(np.asarray(d, np.float64) @ self.rotation.T)
