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
from scipy import ndimage

from bladder4d.geometry import rotation
from bladder4d.io.nifti import apply_affine, voxel_sizes
from bladder4d.mesh.surface import distances_inside, finer_grid


@dataclass(frozen=True)
class Motion:
    """A known, invertible motion of world points (mm), one map per frame t:

        Phi_t(X) = c + drift(t) + Twist_t( L(t) (X - c) + sum_k a_k(t) g_k(X) d_k ),
        g_k(X) = exp(-|X - p_k|^2 / (2 w_k^2)),

    with ``linear`` L(t) (T, 3, 3) (breathing-like scaling, any invertible matrix),
    ``amplitude`` a(t) (T,) mm of a local push at ``push_centre`` p (3,) along the unit
    ``push_direction`` d (3,) of Gaussian width ``push_width`` w mm, or of K pushes (a (T, K),
    p and d (K, 3), w (K,)), a twist about the axis ``twist_axis`` u through c by ``twist``
    (T,) radians per mm along u, and a rigid ``drift`` (T, 3) mm. The twist keeps the
    coordinate along u, so it inverts in closed form; the pushes invert by a contraction
    (their sum's slope, at most sum_k |a_k| / w_k exp(-1/2), below 1 with the linear part
    undone; every preset's is at most 0.61).
    """

    centre: np.ndarray
    linear: np.ndarray
    amplitude: np.ndarray
    push_centre: np.ndarray
    push_direction: np.ndarray
    push_width: float
    twist: np.ndarray | None = None
    twist_axis: np.ndarray | None = None
    drift: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return len(self.amplitude)

    def _pushes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The pushes as K of them: a (T, K), p (K, 3), d (K, 3), w (K,)."""
        return (np.asarray(self.amplitude, dtype=np.float64).reshape(self.n_frames, -1),
                np.asarray(self.push_centre, dtype=np.float64).reshape(-1, 3),
                np.asarray(self.push_direction, dtype=np.float64).reshape(-1, 3),
                np.asarray(self.push_width, dtype=np.float64).reshape(-1))

    def _pushed(self, points: np.ndarray, t: int, directions: np.ndarray) -> np.ndarray:
        """sum_k a_k(t) g_k(points) ``directions``_k: (N, 3) for points (N, 3)."""
        a, centres, _, widths = self._pushes()
        bumps = np.exp(-((points[:, None, :] - centres) ** 2).sum(-1) / (2 * widths**2))
        return (bumps * a[t]) @ directions

    @property
    def largest_push_mm(self) -> float:
        """How far the pushes together move a point at most, mm."""
        return float(np.abs(self._pushes()[0]).sum(1).max())

    def _twist(self, rel: np.ndarray, t: int, sign: float) -> np.ndarray:
        """Rotate (N, 3) offsets from c about u by sign * twist(t) * (offset . u)."""
        if self.twist is None or self.twist[t] == 0:
            return rel
        u = self.twist_axis
        along = rel @ u
        angle = sign * self.twist[t] * along
        cos, sin = np.cos(angle)[:, None], np.sin(angle)[:, None]
        # Rodrigues' rotation of each offset by its own angle
        return rel * cos + np.cross(u, rel) * sin + along[:, None] * u * (1 - cos)

    def _drift(self, t: int) -> np.ndarray:
        return np.zeros(3) if self.drift is None else self.drift[t]

    def forward(self, points: np.ndarray, t: int) -> np.ndarray:
        """Phi_t: frame-0 world points (N, 3) -> their true positions at frame t (N, 3)."""
        points = np.asarray(points, dtype=np.float64)
        inner = ((points - self.centre) @ self.linear[t].T
                 + self._pushed(points, t, self._pushes()[2]))
        return self.centre + self._drift(t) + self._twist(inner, t, 1.0)

    def inverse(self, points: np.ndarray, t: int, tol: float = 1e-7) -> np.ndarray:
        """Phi_t^-1 (N, 3) -> (N, 3): the twist and drift undone in closed form, the push by
        fixed-point iteration (a contraction for the amplitudes we allow)."""
        points = np.asarray(points, dtype=np.float64)
        inner = self._twist(points - self.centre - self._drift(t), t, -1.0)
        inv = np.linalg.inv(self.linear[t]).T
        ref = self.centre + inner @ inv
        if not np.any(self._pushes()[0][t]):
            return ref
        pushes = self._pushes()[2] @ inv  # each push's direction with the linear part undone
        for _ in range(200):
            new = self.centre + inner @ inv - self._pushed(ref, t, pushes)
            if np.abs(new - ref).max() < tol:
                return new
            ref = new
        return ref

    def trajectories(self, points: np.ndarray) -> np.ndarray:
        """(T, N, 3) true positions of frame-0 points (N, 3) at every frame."""
        return np.stack([self.forward(points, t) for t in range(self.n_frames)])

    def to_arrays(self) -> dict[str, np.ndarray]:
        t = self.n_frames
        return {
            "motion/centre": self.centre, "motion/linear": self.linear,
            "motion/amplitude": self.amplitude, "motion/push_centre": self.push_centre,
            "motion/push_direction": self.push_direction,
            "motion/push_width": np.asarray(self.push_width, dtype=np.float64),
            "motion/twist": np.zeros(t) if self.twist is None else self.twist,
            "motion/twist_axis": (np.array([0.0, 0.0, 1.0]) if self.twist_axis is None
                                  else self.twist_axis),
            "motion/drift": np.zeros((t, 3)) if self.drift is None else self.drift,
        }

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray]) -> Motion:
        """Read :meth:`to_arrays`' datasets (older files: ``motion/scale`` (T, 3), diagonal)."""
        linear = (data["motion/linear"] if "motion/linear" in data
                  else np.stack([np.diag(s) for s in data["motion/scale"]]))
        return cls(data["motion/centre"], linear, data["motion/amplitude"],
                   data["motion/push_centre"], data["motion/push_direction"],
                   _scalar_or_array(data["motion/push_width"]), data.get("motion/twist"),
                   data.get("motion/twist_axis"), data.get("motion/drift"))


def _scalar_or_array(value) -> float | np.ndarray:
    value = np.asarray(value, dtype=np.float64)
    return float(value) if value.ndim == 0 else value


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
    linear = np.stack([np.diag(row) for row in scale])
    return Motion(centre, linear, p["push"] * s, push_centre, direction, float(p["push_width"]))


def _phantom_grid(p: dict) -> tuple[tuple[int, ...], np.ndarray, np.ndarray]:
    """The phantom's grid: its shape, (4, 4) affine and every voxel centre (N, 3) world mm."""
    shape = tuple(int(n) for n in p["shape"])
    affine = phantom_affine(shape, p["voxel_size"])
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    return shape, affine, apply_affine(affine, ijk)


def make_frames(p: dict) -> tuple[np.ndarray, np.ndarray, Motion]:
    """Rasterise the phantom: (X, Y, Z, T) uint8 masks, the (4, 4) affine and the motion."""
    shape, affine, world = _phantom_grid(p)
    motion = make_motion(p)
    rng = np.random.default_rng(p["seed"])
    frames = np.zeros((*shape, motion.n_frames), dtype=np.uint8)
    for t in range(motion.n_frames):
        level = reference_level(motion.inverse(world, t), p).reshape(shape)
        inside = level < 0
        if p["jitter"] > 0:
            # the quadric's level over its gradient's length: the depth below the surface
            slope = np.linalg.norm(np.gradient(level, *p["voxel_size"]), axis=0)
            inside = boundary_jitter(-level / np.maximum(slope, 1e-12), p["voxel_size"],
                                     rms_mm=p["jitter"], length_mm=p["jitter_length"],
                                     rng=rng)
        if p["noise"] > 0:
            # flip voxels whose centre lies within about one voxel of the surface
            near = np.abs(level) < 0.08
            inside ^= near & (rng.random(shape) < p["noise"])
        frames[..., t] = inside
    return frames, affine, motion


def rest_mask(p: dict) -> tuple[np.ndarray, np.ndarray]:
    """The phantom's organ at rest on its grid, without noise: (X, Y, Z) bool, (4, 4) affine."""
    shape, affine, world = _phantom_grid(p)
    return reference_level(world, p).reshape(shape) < 0, affine


# ------------------------------------------------------------- known motions of a user's mask
MOTIONS: dict[str, dict] = {
    # relative scaling along the organ's principal axes at the cycle's peak, push amplitude
    # (mm), rigid drift (mm, world), twist (degrees over the organ's half-length) and tilt
    # (degrees of a rigid rotation about an axis across the organ)
    "still": {"scaling": (0.0, 0.0, 0.0), "push": 0.0, "drift": (0.0, 0.0, 0.0), "twist": 0.0,
              "tilt": 0.0},
    "breathing": {"scaling": (0.10, 0.06, -0.10), "push": 5.0, "drift": (0.0, 0.0, 0.0),
                  "twist": 0.0, "tilt": 0.0},
    "large": {"scaling": (0.18, 0.12, -0.18), "push": 8.0, "drift": (4.0, -3.0, 5.0),
              "twist": 0.0, "tilt": 0.0},
    "contraction": {"scaling": (-0.25, -0.20, -0.18), "push": 4.0, "drift": (0.0, 0.0, 0.0),
                    "twist": 0.0, "tilt": 0.0},
    "twist": {"scaling": (0.05, 0.05, -0.05), "push": 0.0, "drift": (0.0, 0.0, 0.0),
              "twist": 20.0, "tilt": 0.0},
    "tilt": {"scaling": (0.10, 0.06, -0.10), "push": 5.0, "drift": (0.0, 0.0, 0.0),
             "twist": 0.0, "tilt": 12.0},
    "drift": {"scaling": (0.0, 0.0, 0.0), "push": 0.0, "drift": (4.0, -3.0, 5.0), "twist": 0.0,
              "tilt": 0.0},
    "push": {"scaling": (0.0, 0.0, 0.0), "push": 5.0, "drift": (0.0, 0.0, 0.0), "twist": 0.0,
             "tilt": 0.0},
    "stretch": {"scaling": (0.10, 0.06, -0.10), "push": 0.0, "drift": (0.0, 0.0, 0.0),
                "twist": 0.0, "tilt": 0.0},
    "voiding": {"scaling": (-0.55, -0.50, -0.45), "push": 4.0, "drift": (0.0, 0.0, 0.0),
                "twist": 0.0, "tilt": 0.0},
    # the largest of each draw (see :func:`random_spec`)
    "random": {"scaling": (0.15, 0.15, 0.15), "push": 6.0, "drift": 7.0, "twist": 10.0,
               "tilt": 12.0},
    # local pushes only, at random places and in random directions (see :func:`bumps_spec`):
    # their count, amplitudes (mm) and widths (a share of the organ's half-length, mm at least)
    "bumps": {"pushes": 4, "push": (1.5, 4.0), "width": (0.3, 0.6), "min_width": 6.0},
}
"""Motion presets of :func:`organ_motion`; every one returns to rest at multiples of the
period (s(t) = sin^2(pi t / period)). ``contraction`` halves the volume at its peak
(0.75 x 0.80 x 0.82 = 0.49), like end-diastole to end-systole; ``tilt`` is breathing with
the organ turned rigidly by 12 degrees at the peak; ``drift`` is the large motion's rigid
translation alone (7.1 mm at the peak, through every sub-voxel offset on the way) and
``push`` breathing's local push alone and ``stretch`` its stretch alone: motions whose truth
is rigid, local or affine only (with no push, how a method splits the motion into an affine
part and the rest does not matter, so that ``stretch`` scores the rest of what the frames
show).
``voiding`` leaves an eighth of the volume at its peak (0.45 x 0.50 x 0.55 = 0.12), a
bladder emptying. ``random`` draws every part afresh from a seed (:func:`random_spec`): a
motion that none of the defaults was chosen on. ``bumps`` is a motion of another kind than
all these: a few local pushes at random places of the surface, each in a random direction
(across the surface, along it, or both), with no scaling, turn or drift of the whole
(:func:`bumps_spec`)."""

# the pushes of ``bumps`` together move no neighbourhood by more than this slope (their sum's
# largest gradient bound, sum_k a_k / w_k exp(-1/2)), as a preset's push does at most: the
# motion stays a diffeomorphism with a contracting inverse
BUMPS_MAX_SLOPE = 0.6

# the push of a random motion is at least this share of its largest
RANDOM_PUSH_FLOOR = 1 / 3


def random_spec(seed: int) -> dict:
    """The ``random`` motion of ``seed``, each part drawn uniformly up to its largest in
    :data:`MOTIONS` ``["random"]``: a scaling of each of three random orthogonal axes
    (``axes`` (3, 3), columns) by -15 to +15 %; a push of 2-6 mm at the organ's far end along
    a random direction (``toward``, unit (3,)), towards its centroid; a rigid drift of 0-7 mm
    in a random direction; a twist of -10 to +10 degrees over the organ's half-length about
    a random axis; a tilt of 0-12 degrees about another. Same seed, same motion."""
    most = MOTIONS["random"]
    rng = np.random.default_rng(seed)

    def unit() -> np.ndarray:
        v = rng.normal(size=3)
        return v / np.linalg.norm(v)

    axes, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return {"scaling": rng.uniform(-1, 1, 3) * np.asarray(most["scaling"]), "axes": axes,
            "push": most["push"] * rng.uniform(RANDOM_PUSH_FLOOR, 1), "toward": unit(),
            "drift": most["drift"] * rng.uniform() * unit(),
            "twist": most["twist"] * rng.uniform(-1, 1), "twist_axis": unit(),
            "tilt": most["tilt"] * rng.uniform(), "tilt_axis": unit()}


def bumps_spec(seed: int) -> dict:
    """The ``bumps`` motion of ``seed``: K = :data:`MOTIONS` ``["bumps"]["pushes"]`` pushes,
    each at a surface point chosen by ``place`` (K,) in [0, 1), along a random unit
    ``direction`` (K, 3), of 1.5-4 mm (``amplitude`` (K,)) and a width of 0.3-0.6 of the
    organ's half-length (``width_share`` (K,)). Same seed, same motion."""
    most = MOTIONS["bumps"]
    rng = np.random.default_rng(seed)
    k = int(most["pushes"])
    direction = rng.normal(size=(k, 3))
    return {"place": rng.uniform(size=k),
            "direction": direction / np.linalg.norm(direction, axis=1, keepdims=True),
            "amplitude": rng.uniform(*most["push"], size=k),
            "width_share": rng.uniform(*most["width"], size=k)}


def _bumps_motion(mask: np.ndarray, affine: np.ndarray, centre: np.ndarray, half: np.ndarray,
                  s: np.ndarray, seed: int) -> Motion:
    """:func:`bumps_spec`'s pushes on the surface of ``mask``, over the cycle ``s`` (T,)."""
    spec = bumps_spec(seed)
    shell = mask & ~ndimage.binary_erosion(mask)
    surface = apply_affine(affine, np.argwhere(shell).astype(np.float64))
    places = surface[(spec["place"] * len(surface)).astype(int)]
    widths = np.maximum(MOTIONS["bumps"]["min_width"], spec["width_share"] * half[0])
    amplitude = spec["amplitude"]
    slope = float((amplitude / widths).sum()) * np.exp(-0.5)
    if slope > BUMPS_MAX_SLOPE:  # a small organ: the same pushes, less far
        amplitude = amplitude * BUMPS_MAX_SLOPE / slope
    n = len(s)
    return Motion(centre, np.repeat(np.eye(3)[None], n, axis=0), s[:, None] * amplitude,
                  places, spec["direction"], widths, np.zeros(n), np.array([0.0, 0.0, 1.0]),
                  np.zeros((n, 3)))


def principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroid (3,), unit principal axes as columns (3, 3), largest first, and the
    half-lengths (3,) mm (2 standard deviations) of world points (N, 3)."""
    centre = points.mean(0)
    values, vectors = np.linalg.eigh(np.cov((points - centre).T))
    order = values.argsort()[::-1]
    return centre, vectors[:, order], 2 * np.sqrt(np.maximum(values[order], 1e-12))


def organ_motion(mask: np.ndarray, affine: np.ndarray, preset: str, frames: int,
                 period: int, *, seed: int = 0) -> Motion:
    """A :data:`MOTIONS` preset fitted to an organ: mask (X, Y, Z) bool on ``affine``.

    Scaling runs along the organ's principal axes (oblique to the grid in general), the push
    presses the organ's far end along its first axis towards the centroid (Gaussian width a
    quarter of the organ's length, at least 8 mm), the twist turns about the first axis, the
    tilt about the bisector of the second and third. ``random``: the axes, the far end's
    direction and the twist's and tilt's axes are those that ``seed`` draws
    (:func:`random_spec`), as are the amounts. ``bumps``: the pushes that ``seed`` draws
    (:func:`bumps_spec`) at points of the mask's boundary voxels, their amplitudes scaled
    down where their slope together would exceed :data:`BUMPS_MAX_SLOPE`.
    """
    inside = apply_affine(affine, np.argwhere(mask).astype(np.float64))
    centre, axes, half = principal_axes(inside)
    t = np.arange(frames, dtype=np.float64)
    s = np.sin(np.pi * t / period) ** 2
    if preset == "bumps":
        return _bumps_motion(mask, affine, centre, half, s, seed)
    if preset == "random":
        spec = random_spec(seed)
        frame, toward = spec["axes"], spec["toward"]
        twist_axis, tilt_axis = spec["twist_axis"], spec["tilt_axis"]
    else:
        spec = MOTIONS[preset]
        frame, toward, twist_axis = axes, axes[:, 0], axes[:, 0]
        tilt_axis = (axes[:, 1] + axes[:, 2]) / np.sqrt(2)  # across the long axis
    scale = frame @ np.diag(spec["scaling"]) @ frame.T
    linear = np.stack([rotation(tilt_axis, spec["tilt"] * st) @ (np.eye(3) + st * scale)
                       for st in s])
    far = inside[np.argmax((inside - centre) @ toward)]
    direction = (centre - far) / np.linalg.norm(centre - far)
    width = max(8.0, 0.5 * half[0])
    twist = s * np.radians(spec["twist"]) / half[0]
    drift = s[:, None] * np.asarray(spec["drift"], dtype=np.float64)
    return Motion(centre, linear, spec["push"] * s, far, direction, width, twist, twist_axis,
                  drift)


# a source axis whose voxels are longer than this many times its smallest side is a thick
# slice: the source is interpolated between such slices before it is moved
THICK_SLICES = 2.0

# the voxels of a frame are first placed to this many mm (the push's inverse converging to
# it), and those whose smoothed-mask value lies within _BAND of neither 0 nor 1 again to
# 1e-7 mm: the others are beyond the Gaussian's reach of the surface, where a 0.01 mm
# error moves a value by far less than the band
COARSE_INVERSE_MM = 1e-2
_BAND = 1e-6


def moving_frames(mask: np.ndarray, affine: np.ndarray, motion: Motion, *,
                  grid_affine: np.ndarray | None = None, smoothing_mm: float = 0.7,
                  margin_mm: float = 6.0, jitter_mm: float = 0.0,
                  jitter_length_mm: float = 5.0, flips: float = 0.0,
                  seed: int = 0, resample_ratio: float = THICK_SLICES,
                  grid_offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Rasterise ``mask`` (X, Y, Z) on ``affine`` moved by every frame of ``motion``.

    Frame t is {x : m(Phi_t^-1(x)) > 0.5}, m the mask smoothed by a Gaussian of
    ``smoothing_mm`` and interpolated trilinearly, so that the frames are sub-voxel
    consistent with the truth. A mask on thick slices (an axis longer than
    ``resample_ratio`` times the smallest voxel side; 0: never) is first drawn on a finer
    grid with its surface interpolated between the slices (:func:`finer_grid`): its own
    staircase of whole slices, moved by part of a slice and rasterised on its own grid
    again, would change only where a terrace passes a slice centre, and the frames would
    not show the motion across the slices that the truth holds (on 1 x 1 x 3 mm slices the
    frames' centroids would miss a drift by up to 0.8 mm). The output lattice has the voxel axes
    of ``grid_affine`` (default ``affine``: the input's own grid, anisotropic or oblique as it
    is), cropped to the organ's extent over all frames plus ``margin_mm``, and moved by
    ``grid_offset`` (a fraction of a voxel, 0 <= offset < 1) along each of its axes: where
    thick slices fall on the organ changes what they show of it, and with it how well the
    motion can be tracked, so that a range of offsets tells the range a user's sequence may
    meet. Returns (X', Y', Z', T) uint8 frames and their (4, 4) affine.

    Segmentation noise, drawn afresh for every frame (seeded by ``seed``: same seed, same
    frames), as a segmentation's frame-to-frame variation: ``jitter_mm`` > 0 moves the
    boundary along its normal by a smooth random offset of that rms (a Gaussian random field
    of correlation length ``jitter_length_mm``; :func:`boundary_jitter` of
    :func:`depth_from_smoothed`), and ``flips`` > 0 then flips each voxel of the boundary
    layers with that probability (:func:`boundary_flips`). The truth stays the motion: the
    noise is what tracking must not follow.
    """
    lattice = np.array(affine if grid_affine is None else grid_affine, dtype=np.float64)
    lattice[:3, 3] += lattice[:3, :3] @ np.full(3, float(grid_offset))
    if resample_ratio > 0:
        mask, affine = finer_grid(mask, np.asarray(affine, dtype=np.float64),
                                  max_ratio=resample_ratio)
    spacing = voxel_sizes(affine)
    field = ndimage.gaussian_filter(mask.astype(np.float32), smoothing_mm / spacing)
    inside = apply_affine(affine, np.argwhere(mask).astype(np.float64))
    lo, hi = inside.min(0), inside.max(0)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                         for z in (lo[2], hi[2])])
    reach = np.concatenate([motion.forward(corners, t) for t in range(motion.n_frames)])
    grow = margin_mm + motion.largest_push_mm + 3 * jitter_mm
    ijk = apply_affine(np.linalg.inv(lattice), reach)
    steps = grow / np.sqrt((lattice[:3, :3] ** 2).sum(0))
    start = np.floor(ijk.min(0) - steps).astype(int)
    shape = tuple(int(n) for n in np.ceil(ijk.max(0) + steps).astype(int) - start + 1)
    out_affine = lattice.copy()
    out_affine[:3, 3] = apply_affine(lattice, start.astype(np.float64))
    grid = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    world = apply_affine(out_affine, grid.reshape(-1, 3).astype(np.float64))
    to_source = np.linalg.inv(affine)
    rng = np.random.default_rng(seed)
    out_spacing = voxel_sizes(out_affine)
    frames = np.zeros((*shape, motion.n_frames), dtype=np.uint8)

    def sampled(points, t, tol):  # the smoothed mask at Phi_t^-1 of world points
        source = apply_affine(to_source, motion.inverse(points, t, tol=tol))
        return ndimage.map_coordinates(field, source.T, order=1, cval=0.0)

    for t in range(motion.n_frames):
        # a coarse inverse everywhere tells the voxels whose value the frame reads (those of
        # the smoothed surface's band, between 0 and 1); there it is taken to 1e-7 mm
        values = sampled(world, t, COARSE_INVERSE_MM)
        band = np.nonzero((values > _BAND) & (values < 1 - _BAND))[0]
        if len(band):
            values[band] = sampled(world[band], t, 1e-7)
        values = values.reshape(shape)
        if jitter_mm > 0:
            depth = depth_from_smoothed(values, smoothing_mm, out_spacing)
            frame = boundary_jitter(depth, out_spacing, rms_mm=jitter_mm,
                                    length_mm=jitter_length_mm, rng=rng)
        else:
            frame = values > 0.5
        if flips > 0:
            frame = boundary_flips(frame, flips, rng)
        frames[..., t] = frame
    return frames, out_affine


def rasterised(mask: np.ndarray, affine: np.ndarray, grid_affine: np.ndarray, *,
               smoothing_mm: float = 0.7) -> tuple[np.ndarray, np.ndarray]:
    """``mask`` (X, Y, Z) bool on ``affine`` drawn at rest on the voxel axes of
    ``grid_affine``, as :func:`moving_frames` draws its frames: the (X', Y', Z') bool mask
    and its (4, 4) affine (an organ as another scanner's grid would show it)."""
    still = organ_motion(mask, affine, "still", 1, 2)
    frames, out_affine = moving_frames(mask, affine, still, grid_affine=grid_affine,
                                       smoothing_mm=smoothing_mm)
    return frames[..., 0] > 0, out_affine


# the smoothed mask is read as a depth only this close to 0 and 1 (a depth of 3.7 sigmas)
_DEPTH_CLIP = 1e-4


def depth_from_smoothed(values: np.ndarray, smoothing_mm: float,
                        spacing: np.ndarray) -> np.ndarray:
    """Depth below the surface (mm, < 0 outside) of the 0.5 level of a mask smoothed by a
    Gaussian of ``smoothing_mm``, sampled on a grid of ``spacing`` mm: sigma * Phi^-1(value)
    near it (exact for a plane), farther than that 3.7 sigmas at least the distance to the
    nearest grid point on the other side, so that no offset of a few sigmas lifts a speck
    far from the organ."""
    from scipy.special import ndtri

    depth = smoothing_mm * ndtri(np.clip(values, _DEPTH_CLIP, 1 - _DEPTH_CLIP))
    inside = values > 0.5
    far = np.where(inside, distances_inside(inside, spacing), -distances_inside(~inside, spacing))
    clipped = (values <= _DEPTH_CLIP) | (values >= 1 - _DEPTH_CLIP)
    return np.where(clipped & (np.abs(far) > np.abs(depth)), far, depth)


def boundary_jitter(depth_mm: np.ndarray, spacing: np.ndarray, *, rms_mm: float,
                    length_mm: float, rng: np.random.Generator) -> np.ndarray:
    """The mask (X, Y, Z) bool of a surface moved along its normal by a smooth random offset:
    where the depth below the surface ``depth_mm`` (sampled on a grid of ``spacing`` mm) plus
    the offset is positive. The offset is white noise smoothed by a Gaussian of ``length_mm``
    (its correlation length), scaled to an rms of ``rms_mm``."""
    sigma = length_mm / np.asarray(spacing, dtype=np.float64)
    # periodic, so that the field's variance is the same everywhere: that of one filtered
    # impulse's sum of squares, along each axis (the sample's own std would count the box's
    # edges, and wander with the box's size)
    noise = ndimage.gaussian_filter(rng.standard_normal(depth_mm.shape), sigma, mode="wrap")
    variance = 1.0
    for s in sigma:
        impulse = np.zeros(2 * int(np.ceil(4 * s)) + 1)
        impulse[len(impulse) // 2] = 1.0
        variance *= float((ndimage.gaussian_filter1d(impulse, s, mode="constant") ** 2).sum())
    return depth_mm + noise * (rms_mm / np.sqrt(variance)) > 0


def boundary_flips(mask: np.ndarray, probability: float,
                   rng: np.random.Generator) -> np.ndarray:
    """``mask`` (X, Y, Z) bool with each voxel of its two boundary layers (inside voxels with
    an outside face neighbour, and the outside voxels next to them) flipped with
    ``probability``."""
    layer = mask ^ ndimage.binary_erosion(mask) | (ndimage.binary_dilation(mask) & ~mask)
    return mask ^ (layer & (rng.random(mask.shape) < probability))
