"""A synthetic 4D bladder-like sequence with a known, analytic, invertible motion.

Reference shape (world mm, centre ``c``): a flattened, slightly sheared ellipsoid whose upper
half is a taller dome,

    phi0(X) = (x'/a)^2 + (y/b)^2 + (z/c_z)^2 - 1,  x' = x - skew*z,  c_z = dome if z > 0 else c,

with (x, y, z) = X - c. The motion maps a frame-0 point X to frame t as

    Phi_t(X) = c + A(t) (X - c) + push * s(t) * d * exp(-|X - p|^2 / (2 w^2)),

A(t) = I + diag(scaling) * s(t), s(t) = sin^2(pi t / period): breathing-like cycles of global
anisotropic compression/swelling plus a local push of the dome (``p`` on the dome, ``d`` towards
the centre). Frame t's mask is {x : phi0(Phi_t^-1(x)) < 0}; the inverse is a contraction fixed
point, solved to 1e-7 mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bladder4d.io.nifti import apply_affine


@dataclass(frozen=True)
class Motion:
    """The analytic motion, all in world mm. ``scale`` is (T, 3), ``amplitude`` (T,)."""

    centre: np.ndarray
    scale: np.ndarray
    amplitude: np.ndarray
    push_centre: np.ndarray
    push_direction: np.ndarray
    push_width: float

    @property
    def n_frames(self) -> int:
        return len(self.amplitude)

    def forward(self, points: np.ndarray, t: int) -> np.ndarray:
        """Phi_t: frame-0 world points (N, 3) -> their true positions at frame t (N, 3)."""
        points = np.asarray(points, dtype=np.float64)
        bump = np.exp(-((points - self.push_centre) ** 2).sum(-1) / (2 * self.push_width**2))
        return (self.centre + self.scale[t] * (points - self.centre)
                + self.amplitude[t] * bump[:, None] * self.push_direction)

    def inverse(self, points: np.ndarray, t: int, tol: float = 1e-7) -> np.ndarray:
        """Phi_t^-1 by fixed-point iteration (a contraction for the parameters we allow)."""
        points = np.asarray(points, dtype=np.float64)
        ref = self.centre + (points - self.centre) / self.scale[t]
        for _ in range(200):
            bump = np.exp(-((ref - self.push_centre) ** 2).sum(-1) / (2 * self.push_width**2))
            new = self.centre + (
                points - self.centre - self.amplitude[t] * bump[:, None] * self.push_direction
            ) / self.scale[t]
            if np.abs(new - ref).max() < tol:
                return new
            ref = new
        return ref

    def trajectories(self, points: np.ndarray) -> np.ndarray:
        """(T, N, 3) true positions of frame-0 points (N, 3) at every frame."""
        return np.stack([self.forward(points, t) for t in range(self.n_frames)])

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "motion/centre": self.centre, "motion/scale": self.scale,
            "motion/amplitude": self.amplitude, "motion/push_centre": self.push_centre,
            "motion/push_direction": self.push_direction,
            "motion/push_width": np.float64(self.push_width),
        }

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray]) -> Motion:
        return cls(data["motion/centre"], data["motion/scale"], data["motion/amplitude"],
                   data["motion/push_centre"], data["motion/push_direction"],
                   float(data["motion/push_width"]))


def phantom_affine(shape, voxel_size) -> np.ndarray:
    """Diagonal affine whose grid centre is the world origin."""
    affine = np.diag([*map(float, voxel_size), 1.0])
    affine[:3, 3] = -(np.asarray(shape) - 1) / 2 * np.asarray(voxel_size, dtype=float)
    return affine


def reference_level(points: np.ndarray, p: dict) -> np.ndarray:
    """phi0 at world points (..., 3): negative inside the frame-0 organ."""
    a, b, c = p["semi_axes"]
    rel = points - _centre(p)
    cz = np.where(rel[..., 2] > 0, p["dome"], c)
    xs = rel[..., 0] - p["skew"] * rel[..., 2]
    return (xs / a) ** 2 + (rel[..., 1] / b) ** 2 + (rel[..., 2] / cz) ** 2 - 1


def _centre(p: dict) -> np.ndarray:
    return np.array([0.0, 0.0, (p["semi_axes"][2] - p["dome"]) / 2])


def make_motion(p: dict) -> Motion:
    """The breathing motion for the ``[phantom]`` parameters ``p``."""
    t = np.arange(p["frames"], dtype=np.float64)
    s = np.sin(np.pi * t / p["period"]) ** 2
    scale = 1.0 + s[:, None] * np.asarray(p["scaling"], dtype=np.float64)
    centre = _centre(p)
    a = p["semi_axes"][0]
    push_centre = centre + np.array([0.4 * a, 0.0, 0.9 * p["dome"]])
    direction = (centre - push_centre) / np.linalg.norm(centre - push_centre)
    return Motion(centre, scale, p["push"] * s, push_centre, direction, float(p["push_width"]))


def make_frames(p: dict) -> tuple[np.ndarray, np.ndarray, Motion]:
    """Rasterise the phantom: (X, Y, Z, T) uint8 masks, the (4, 4) affine and the motion."""
    shape = tuple(int(n) for n in p["shape"])
    affine = phantom_affine(shape, p["voxel_size"])
    motion = make_motion(p)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    world = apply_affine(affine, ijk)
    rng = np.random.default_rng(p["seed"])
    frames = np.zeros((*shape, motion.n_frames), dtype=np.uint8)
    for t in range(motion.n_frames):
        level = reference_level(motion.inverse(world, t), p).reshape(shape)
        inside = level < 0
        if p["noise"] > 0:
            # flip voxels whose centre lies within about one voxel of the surface
            near = np.abs(level) < 0.08
            inside ^= near & (rng.random(shape) < p["noise"])
        frames[..., t] = inside
    return frames, affine, motion
