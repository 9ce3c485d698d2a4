"""Synthetic terrains for the rover: seeded height fields with an exact triangle mesh.

A :class:`Terrain` is a regular height grid.  ``heights[j, i]`` is the ground height at
``x = origin[0] + i * resolution``, ``y = origin[1] + j * resolution``.  The surface
between grid points is the triangle mesh returned by :meth:`Terrain.mesh`: every grid
cell is split along the diagonal from its (i, j) corner to its (i + 1, j + 1) corner.
:meth:`Terrain.height_at` interpolates on exactly those triangles, so the laser
(open3d ray casting), the physics (pybullet) and the ground truth agree to float32
precision.

The rover walks along +x from about x = 1, y = 0; every terrain spans
x in [0, length] and y in [-width / 2, width / 2].
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter

KINDS = ("flat", "rocky", "slope", "ditch", "steps")

#: Start of any feature (ramp, steps) along x, metres; the start pad before it is level.
FEATURE_START_X = 3.0
#: Rocks are kept out of x < ROCK_FREE_X so the rover starts on flat-ish ground.
ROCK_FREE_X = 1.5


@dataclass(eq=False)  # holds arrays: compare by identity
class Terrain:
    """A height-field terrain sampled on a regular grid (see the module docstring)."""

    kind: str
    seed: int
    heights: np.ndarray
    resolution: float
    origin: tuple[float, float]
    #: Parameters of the generated features (e.g. ``slope_deg``, ``ditch_x``, ``step_edges``).
    meta: dict[str, Any] = field(default_factory=dict)
    _mesh: tuple[np.ndarray, np.ndarray] | None = field(
        default=None, init=False, repr=False, compare=False
    )

    # ------------------------------------------------------------------ geometry
    @property
    def shape(self) -> tuple[int, int]:
        """Grid shape ``(ny, nx)``."""
        return self.heights.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` of the grid, metres."""
        ny, nx = self.heights.shape
        x0, y0 = self.origin
        return (x0, x0 + (nx - 1) * self.resolution, y0, y0 + (ny - 1) * self.resolution)

    def _locate(
        self, x: Any, y: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Cell indices, in-cell fractions and the four corner heights for points (x, y).

        Points outside the grid are clamped to its border.
        """
        ny, nx = self.heights.shape
        fx = (np.asarray(x, dtype=np.float64) - self.origin[0]) / self.resolution
        fy = (np.asarray(y, dtype=np.float64) - self.origin[1]) / self.resolution
        fx, fy = np.broadcast_arrays(fx, fy)
        i = np.clip(np.floor(fx).astype(np.int64), 0, nx - 2)
        j = np.clip(np.floor(fy).astype(np.int64), 0, ny - 2)
        tx = np.clip(fx - i, 0.0, 1.0)
        ty = np.clip(fy - j, 0.0, 1.0)
        h = self.heights
        return i, j, tx, ty, h[j, i], h[j, i + 1], h[j + 1, i], h[j + 1, i + 1]

    def height_at(self, x: Any, y: Any) -> Any:
        """Ground height at world (x, y), interpolated on the mesh triangles.

        Accepts scalars or arrays (broadcast together); returns a float for scalar input,
        else an array.  Outside the grid the border height is returned.
        """
        _, _, tx, ty, h00, h10, h01, h11 = self._locate(x, y)
        lower = tx >= ty  # triangle (00, 10, 11) below the diagonal, (00, 11, 01) above
        z = np.where(
            lower,
            h00 + tx * (h10 - h00) + ty * (h11 - h10),
            h00 + ty * (h01 - h00) + tx * (h11 - h01),
        )
        return float(z) if z.ndim == 0 else z

    def gradient_at(self, x: Any, y: Any) -> tuple[Any, Any]:
        """Surface gradient ``(dz/dx, dz/dy)`` of the mesh triangle under (x, y)."""
        _, _, tx, ty, h00, h10, h01, h11 = self._locate(x, y)
        lower = tx >= ty
        r = self.resolution
        gx = np.where(lower, h10 - h00, h11 - h01) / r
        gy = np.where(lower, h11 - h10, h01 - h00) / r
        if gx.ndim == 0:
            return float(gx), float(gy)
        return gx, gy

    def slope_at(self, x: Any, y: Any) -> Any:
        """Inclination of the mesh triangle under (x, y), radians (0 = level)."""
        gx, gy = self.gradient_at(x, y)
        s = np.arctan(np.hypot(gx, gy))
        return float(s) if np.ndim(s) == 0 else s

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Triangle mesh of the surface: vertices ``(ny*nx, 3)`` float32, triangles uint32.

        Vertex ``j * nx + i`` is grid point (i, j).  Triangles wind counter-clockwise seen
        from above (normals point up).  The result is cached; do not modify it.
        """
        if self._mesh is None:
            ny, nx = self.heights.shape
            xs = self.origin[0] + np.arange(nx) * self.resolution
            ys = self.origin[1] + np.arange(ny) * self.resolution
            gx, gy = np.meshgrid(xs, ys)
            vertices = np.stack([gx, gy, self.heights], axis=-1).reshape(-1, 3).astype(np.float32)
            idx = np.arange(ny * nx, dtype=np.uint32).reshape(ny, nx)
            v00 = idx[:-1, :-1].ravel()
            v10 = idx[:-1, 1:].ravel()
            v01 = idx[1:, :-1].ravel()
            v11 = idx[1:, 1:].ravel()
            tri = np.concatenate(
                [np.stack([v00, v10, v11], axis=1), np.stack([v00, v11, v01], axis=1)], axis=0
            ).astype(np.uint32)
            self._mesh = (vertices, np.ascontiguousarray(tri))
        return self._mesh


# ---------------------------------------------------------------------- generators
def _grid(length: float, width: float, resolution: float) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """World x, y coordinates of every grid point, and the grid origin."""
    nx = int(round(length / resolution)) + 1
    ny = int(round(width / resolution)) + 1
    origin = (0.0, -width / 2.0)
    xs = origin[0] + np.arange(nx) * resolution
    ys = origin[1] + np.arange(ny) * resolution
    gx, gy = np.meshgrid(xs, ys)
    return gx, gy, origin


def _roughness(rng: np.random.Generator, shape: tuple[int, int], resolution: float,
               amplitude: float, correlation: float = 0.15) -> np.ndarray:
    """Smooth seeded noise with standard deviation ``amplitude`` and ~``correlation`` m scale."""
    white = rng.standard_normal(shape)
    smooth = gaussian_filter(white, sigma=max(correlation / resolution, 0.5), mode="reflect")
    std = float(smooth.std())
    return smooth * (amplitude / std) if std > 0 else smooth


def _rocks(rng: np.random.Generator, gx: np.ndarray, gy: np.ndarray, density: float,
           sharp_fraction: float, h_range: tuple[float, float]) -> tuple[np.ndarray, list[dict[str, float]]]:
    """Seeded boulders: smooth Gaussian bumps and sharp, steep-sided faceted rocks.

    Rocks are combined by maximum (they do not stack).  Returns heights and a rock list.
    """
    x0, x1 = float(gx.min()), float(gx.max())
    y0, y1 = float(gy.min()), float(gy.max())
    area = (x1 - ROCK_FREE_X) * (y1 - y0)
    n = int(rng.poisson(density * max(area, 0.0)))
    z = np.zeros_like(gx)
    res = float(gx[0, 1] - gx[0, 0]) if gx.shape[1] > 1 else 0.05
    rocks: list[dict[str, float]] = []
    for _ in range(n):
        h = float(rng.uniform(*h_range))
        r = float(rng.uniform(0.12, 0.22) + 0.6 * h)          # taller rocks are wider
        sharp = bool(rng.random() < sharp_fraction)
        cx = float(rng.uniform(ROCK_FREE_X + r, x1))
        cy = float(rng.uniform(y0, y1))
        aspect = float(rng.uniform(0.6, 1.0))
        theta = float(rng.uniform(0.0, np.pi))
        # Work on the bounding window only.
        i0 = max(int((cx - r - x0) / res) - 1, 0)
        i1 = min(int((cx + r - x0) / res) + 2, gx.shape[1])
        j0 = max(int((cy - r - y0) / res) - 1, 0)
        j1 = min(int((cy + r - y0) / res) + 2, gx.shape[0])
        if i0 >= i1 or j0 >= j1:
            continue
        dx = gx[j0:j1, i0:i1] - cx
        dy = gy[j0:j1, i0:i1] - cy
        c, s = np.cos(theta), np.sin(theta)
        u = (c * dx + s * dy)
        v = (-s * dx + c * dy) / aspect
        if sharp:
            # Faceted (L1/L2 blend) mesa: steep flanks over the outer 45 % of the radius.
            d = (0.5 * (np.abs(u) + np.abs(v)) + 0.5 * np.hypot(u, v)) / r
            bump = h * np.clip((1.0 - d) / 0.45, 0.0, 1.0)
            bump *= 1.0 - 0.15 * np.clip(d, 0.0, 1.0)          # slightly domed top
        else:
            d2 = (u * u + v * v) / (r * r)
            bump = h * np.exp(-4.0 * d2)
            bump[d2 > 1.0] = 0.0
        np.maximum(z[j0:j1, i0:i1], bump, out=z[j0:j1, i0:i1])
        rocks.append({"x": cx, "y": cy, "height": h, "radius": r, "sharp": float(sharp)})
    return z, rocks


def make_terrain(
    kind: str,
    seed: int = 0,
    length: float = 30.0,
    width: float = 8.0,
    resolution: float = 0.05,
    *,
    slope_deg: float = 15.0,
    ramp_length: float = 6.0,
    ditch_x: float = 5.0,
    ditch_width: float = 0.4,
    ditch_depth: float = 0.3,
    n_steps: int = 6,
    step_depth: float = 1.0,
    rock_density: float = 0.8,
    noise: float | None = None,
) -> Terrain:
    """Build a seeded terrain of one of :data:`KINDS`.

    * ``flat``  -- zero everywhere (no noise).
    * ``rocky`` -- boulders 0.05-0.35 m tall (smooth bumps and ~40 % sharp rocks), about
      ``rock_density`` per m^2, none in x < 1.5 m.
    * ``slope`` -- level to x = 3, then a ramp of ``slope_deg`` (<= 30) over
      ``ramp_length`` m, then a plateau.
    * ``ditch`` -- a trench ``ditch_width`` wide (bottom), ``ditch_depth`` deep, across
      the path centred at ``ditch_x``.
    * ``steps`` -- from x = 3, ``n_steps`` steps up, each ``step_depth`` deep and
      0.1-0.2 m high (seeded), then a plateau.

    All but ``flat`` carry mild smooth noise (std ``noise``; default 5 mm, 8 mm rocky).
    The same arguments always give the same terrain.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown terrain kind {kind!r}; expected one of {KINDS}")
    if not 0.0 <= slope_deg <= 30.0:
        raise ValueError("slope_deg must be within [0, 30]")
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    gx, gy, origin = _grid(length, width, resolution)
    meta: dict[str, Any] = {"length": length, "width": width}
    tol = 1e-6 * resolution

    if kind == "flat":
        z = np.zeros_like(gx)
    elif kind == "rocky":
        z, rocks = _rocks(rng, gx, gy, rock_density, sharp_fraction=0.4, h_range=(0.05, 0.35))
        meta.update(rocks=rocks, rock_free_x=ROCK_FREE_X)
    elif kind == "slope":
        t = np.tan(np.radians(slope_deg))
        run = np.clip(gx - FEATURE_START_X, 0.0, ramp_length)
        z = run * t
        meta.update(slope_deg=slope_deg, ramp_start=FEATURE_START_X,
                    ramp_end=FEATURE_START_X + ramp_length, plateau_height=ramp_length * t)
    elif kind == "ditch":
        z = np.zeros_like(gx)
        z[np.abs(gx - ditch_x) <= ditch_width / 2.0 + tol] = -ditch_depth
        meta.update(ditch_x=ditch_x, ditch_width=ditch_width, ditch_depth=ditch_depth)
    else:  # steps
        rises = rng.uniform(0.1, 0.2, size=n_steps)
        edges = FEATURE_START_X + step_depth * np.arange(n_steps)
        levels = np.concatenate([[0.0], np.cumsum(rises)])
        k = np.searchsorted(edges, gx + tol, side="right")    # number of edges at or behind x
        z = levels[k]
        meta.update(step_edges=edges.tolist(), step_rises=rises.tolist(),
                    step_levels=levels.tolist(), step_depth=step_depth)

    if kind != "flat":
        amp = noise if noise is not None else (0.008 if kind == "rocky" else 0.005)
        if amp > 0:
            z = z + _roughness(rng, gx.shape, resolution, amp)
        meta["noise"] = amp
    return Terrain(kind=kind, seed=seed, heights=np.ascontiguousarray(z, dtype=np.float64),
                   resolution=resolution, origin=origin, meta=meta)
