"""World-fixed elevation map built from laser points, with per-cell uncertainty.

Every cell keeps a height estimate and its variance (a 1-D Kalman filter), and the
highest accepted point seen (the max-height layer).  A scan is fused in one vectorised
pass (:func:`fuse_points_numpy`):

1. each point is binned into its cell (cells are centred on ``origin + (i, j) * res``);
2. its height variance comes from the range noise model ``sigma(r) = s0 + k r^2`` plus a
   small representation term for the height variation inside one cell;
3. points in already known cells are gated against the prior with the Mahalanobis
   distance ``|z - h| / sqrt(var_h + var_z) > gate`` (outliers, spikes);
4. the accepted points of a cell are combined into ONE measurement by inverse-variance
   weighting (``np.bincount``), then ONE Kalman update per touched cell;
5. cells whose points were all gated get their variance inflated (as ETH
   ``elevation_mapping`` does), so a real, persistent change is accepted after a few
   scans while a lone spike is not.

Unknown cells stay unknown: ``height``/``max_height`` NaN and ``variance`` inf.
Derived layers (slope, roughness, step) are computed lazily and cached until the next
fuse.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np
from scipy.ndimage import maximum_filter, minimum_filter, uniform_filter

if TYPE_CHECKING:  # pragma: no cover
    from rover.terrain import Terrain

#: Default range-noise model, matching :class:`rover.laser.ScannerConfig`.
NOISE_SIGMA0 = 0.005
NOISE_K = 0.0008


def fuse_points_numpy(
    height: np.ndarray,
    variance: np.ndarray,
    max_height: np.ndarray,
    cells: np.ndarray,
    z: np.ndarray,
    var_z: np.ndarray,
    gate: float,
    outlier_variance: float,
    min_variance: float,
) -> tuple[int, int]:
    """Fuse per-point height measurements into flat map layers, in place.

    ``height``, ``variance``, ``max_height`` are flat float32 arrays of length
    ``ncell + 1``: the last element is a scratch cell that receives invalid points
    (``cells == ncell``) and is reset afterwards.  ``z`` and ``var_z`` (float32) are the
    point heights and variances.  Returns ``(cells_updated, points_gated)``.
    """
    ncell = height.size - 1
    dz = z - height[cells]
    # Mahalanobis gate against the prior.  A NaN prior (unknown cell, and the scratch
    # cell) compares False, so unknown cells are never gated.
    gated = dz * dz > np.float32(gate * gate) * (variance[cells] + var_z)
    w = np.float32(1.0) / var_z
    w[gated] = 0.0
    acc_cells = np.where(gated, ncell, cells)

    # One inverse-variance-weighted measurement per touched cell.
    W = np.bincount(acc_cells, weights=w, minlength=ncell + 1)
    S = np.bincount(acc_cells, weights=w * z, minlength=ncell + 1)
    W[ncell] = 0.0
    touched = np.flatnonzero(W > 0.0)
    wt = W[touched]
    zm = S[touched] / wt
    vm = 1.0 / wt
    # One Kalman update per touched cell (float64 on the few touched cells).
    hp = height[touched].astype(np.float64)
    vp = variance[touched].astype(np.float64)
    unknown = ~np.isfinite(hp)
    hp[unknown] = 0.0
    vp[unknown] = 1.0                               # placeholder, replaced below
    gain = np.where(unknown, 1.0, vp / (vp + vm))   # K = P / (P + R); 1 for a new cell
    height[touched] = hp + gain * (zm - hp)
    variance[touched] = np.maximum(np.where(unknown, vm, (1.0 - gain) * vp), min_variance)

    np.fmax.at(max_height, acc_cells, z)

    n_gated = int(np.count_nonzero(gated))
    if n_gated:
        # Cells whose every point was gated: inflate the variance (ETH-style), so a
        # persistent change wins after a few scans while a lone spike does not.
        G = np.bincount(cells[gated], minlength=ncell + 1)
        G[touched] = 0
        G[ncell] = 0
        variance[np.flatnonzero(G)] += np.float32(outlier_variance)
    height[ncell] = np.nan
    variance[ncell] = np.inf
    max_height[ncell] = np.nan
    return int(touched.size), n_gated


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Optional pre-filter: open3d voxel-grid down-sampling (centroid per voxel).

    About 5 ms per 100k points here, i.e. as much as a whole fuse; use it when clouds
    are much denser than the map cells.
    """
    import open3d as o3d  # heavy import kept local

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    return np.asarray(pc.voxel_down_sample(voxel).points)


class ElevationMap:
    """World-fixed grid; per-cell 1-D Kalman fusion of height with variance, max-height layer,
    Mahalanobis gating of outliers, unknown cells kept unknown (NaN).

    ``extent = (xmin, xmax, ymin, ymax)``; cell (j, i) is centred at
    ``(xmin + i * resolution, ymin + j * resolution)`` so a map with the same extent and
    resolution as a :class:`~rover.terrain.Terrain` has its cell centres on the terrain
    grid points.
    """

    def __init__(
        self,
        extent: tuple[float, float, float, float],
        resolution: float = 0.05,
        gate: float = 2.5,
        *,
        noise_sigma0: float = NOISE_SIGMA0,
        noise_k: float = NOISE_K,
        cell_sigma: float | None = None,
        outlier_variance: float = 4e-3,
        min_variance: float = 1e-6,
        roughness_window: int = 5,
        step_window: int = 3,
    ) -> None:
        xmin, xmax, ymin, ymax = (float(v) for v in extent)
        if xmax <= xmin or ymax <= ymin or resolution <= 0:
            raise ValueError("empty extent or non-positive resolution")
        self.resolution: float = float(resolution)
        self.origin: tuple[float, float] = (xmin, ymin)
        nx = int(round((xmax - xmin) / resolution)) + 1
        ny = int(round((ymax - ymin) / resolution)) + 1
        self.shape: tuple[int, int] = (ny, nx)
        self.gate = float(gate)
        self.noise_sigma0 = float(noise_sigma0)
        self.noise_k = float(noise_k)
        #: std of the terrain height inside one cell, added to every point's variance
        self.cell_sigma = 0.2 * self.resolution if cell_sigma is None else float(cell_sigma)
        self.outlier_variance = float(outlier_variance)
        self.min_variance = float(min_variance)
        self.roughness_window = int(roughness_window)
        self.step_window = int(step_window)
        n = ny * nx
        # One extra scratch element at the end of each flat buffer (see fuse_points_numpy).
        self._h = np.full(n + 1, np.nan, dtype=np.float32)
        self._v = np.full(n + 1, np.inf, dtype=np.float32)
        self._m = np.full(n + 1, np.nan, dtype=np.float32)
        self._layers: dict[str, np.ndarray] | None = None
        self.scans_fused = 0

    # ------------------------------------------------------------------ layers
    @property
    def height(self) -> np.ndarray:
        """Fused height (ny, nx) float32, NaN where unknown (a live view of the map state)."""
        return self._h[:-1].reshape(self.shape)

    @property
    def variance(self) -> np.ndarray:
        """Height variance (ny, nx) float32, m^2, inf where unknown (live view)."""
        return self._v[:-1].reshape(self.shape)

    @property
    def max_height(self) -> np.ndarray:
        """Highest accepted point per cell (ny, nx) float32, NaN where unknown (live view).

        Noise makes it biased upwards (it is a maximum): it is an obstacle layer, not a
        height estimate.
        """
        return self._m[:-1].reshape(self.shape)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` of the cell centres."""
        ny, nx = self.shape
        x0, y0 = self.origin
        return (x0, x0 + (nx - 1) * self.resolution, y0, y0 + (ny - 1) * self.resolution)

    # ------------------------------------------------------------------ fusion
    def point_sigma(self, ranges: np.ndarray) -> np.ndarray:
        """Range-noise standard deviation for points at ``ranges`` metres."""
        return self.noise_sigma0 + self.noise_k * np.square(ranges)

    def fuse(self, points: np.ndarray, sensor_origin: np.ndarray) -> dict[str, Any]:
        """Fuse a world-frame point cloud ``(N, 3)`` seen from ``sensor_origin``.

        Returns ``{"points": points inside the map, "cells_updated", "gated": points
        rejected by the Mahalanobis gate, "ms": wall time}``.
        """
        t0 = time.perf_counter()
        p = np.asarray(points)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError("points must be (N, 3)")
        ny, nx = self.shape
        ncell = ny * nx
        f32 = np.float32
        # One pass: contiguous float32 columns (column access on (N, 3) is strided).
        pt = p.T.astype(f32)
        x, y, z = pt[0], pt[1], pt[2]
        inv = f32(1.0 / self.resolution)
        fi = (x - f32(self.origin[0])) * inv + f32(0.5)
        fj = (y - f32(self.origin[1])) * inv + f32(0.5)
        inside = (fi >= 0.0) & (fi < nx) & (fj >= 0.0) & (fj < ny) & np.isfinite(z)
        with np.errstate(invalid="ignore"):
            cells = fj.astype(np.intp) * nx + fi.astype(np.intp)
        cells[~inside] = ncell
        s = np.asarray(sensor_origin, dtype=np.float64).reshape(3).astype(f32)
        dx = x - s[0]
        dy = y - s[1]
        dzs = z - s[2]
        r2 = dx * dx + dy * dy + dzs * dzs
        sigma = f32(self.noise_sigma0) + f32(self.noise_k) * r2
        var_z = sigma * sigma + f32(self.cell_sigma * self.cell_sigma)
        updated, gated = fuse_points_numpy(
            self._h, self._v, self._m, cells, z, var_z, self.gate,
            self.outlier_variance, self.min_variance,
        )
        self._layers = None
        self.scans_fused += 1
        return {
            "points": int(np.count_nonzero(inside)),
            "cells_updated": updated,
            "gated": gated,
            "ms": (time.perf_counter() - t0) * 1e3,
        }

    def fuse_scan(self, scan: Any) -> dict[str, Any]:
        """Convenience: fuse a :class:`rover.laser.Scan`."""
        return self.fuse(scan.points, scan.origin)

    def clear(self) -> None:
        """Forget everything (all cells unknown)."""
        self._h.fill(np.nan)
        self._v.fill(np.inf)
        self._m.fill(np.nan)
        self._layers = None
        self.scans_fused = 0

    # ------------------------------------------------------------------ derived layers
    def layers(self) -> dict[str, np.ndarray]:
        """All layers as (ny, nx) arrays, cached until the next :meth:`fuse`.

        ``height``, ``variance``, ``max_height`` (float64 copies), ``known`` (bool), ``slope`` (radians, from
        a 3x3 Sobel gradient), ``roughness`` (m, ``|h - mean|`` over a
        ``roughness_window`` square of known cells), ``step`` (m, max - min over a
        ``step_window`` square of known cells).  Derived layers are NaN where the cell
        is unknown; slope is also NaN next to unknown cells.
        """
        if self._layers is not None:
            return self._layers
        h = self.height.astype(np.float64)
        known = np.isfinite(h)
        r = self.resolution
        # Sobel gradient (NaN propagates from unknown neighbours and the border).
        hp = np.pad(h, 1, mode="constant", constant_values=np.nan)
        gx = ((hp[:-2, 2:] - hp[:-2, :-2]) + 2.0 * (hp[1:-1, 2:] - hp[1:-1, :-2])
              + (hp[2:, 2:] - hp[2:, :-2])) / (8.0 * r)
        gy = ((hp[2:, :-2] - hp[:-2, :-2]) + 2.0 * (hp[2:, 1:-1] - hp[:-2, 1:-1])
              + (hp[2:, 2:] - hp[:-2, 2:])) / (8.0 * r)
        slope = np.arctan(np.hypot(gx, gy))

        kf = known.astype(np.float64)
        h0 = np.where(known, h, 0.0)
        wr = self.roughness_window
        cnt = uniform_filter(kf, size=wr, mode="constant", cval=0.0)
        tot = uniform_filter(h0, size=wr, mode="constant", cval=0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = tot / cnt
        roughness = np.where(known, np.abs(h - mean), np.nan)

        ws = self.step_window
        hi = maximum_filter(np.where(known, h, -np.inf), size=ws, mode="nearest")
        lo = minimum_filter(np.where(known, h, np.inf), size=ws, mode="nearest")
        step = np.where(known, hi - lo, np.nan)

        self._layers = {
            "height": h,
            "variance": self.variance.astype(np.float64),
            "max_height": self.max_height.astype(np.float64),
            "known": known,
            "slope": slope,
            "roughness": roughness,
            "step": step,
        }
        return self._layers

    # ------------------------------------------------------------------ lookup
    def cell_of(self, x: Any, y: Any) -> tuple[int, int] | tuple[np.ndarray, np.ndarray]:
        """Cell ``(j, i)`` (row, col) containing world (x, y); may lie outside the map.

        Scalars give ints, arrays give int arrays.
        """
        fi = np.floor((np.asarray(x, dtype=np.float64) - self.origin[0]) / self.resolution + 0.5)
        fj = np.floor((np.asarray(y, dtype=np.float64) - self.origin[1]) / self.resolution + 0.5)
        if fi.ndim == 0 and fj.ndim == 0:
            return int(fj), int(fi)
        fi, fj = np.broadcast_arrays(fi, fj)
        return fj.astype(np.int64), fi.astype(np.int64)

    def center_of(self, j: Any, i: Any) -> tuple[float, float] | tuple[np.ndarray, np.ndarray]:
        """World (x, y) of the centre of cell (j, i)."""
        x = self.origin[0] + np.asarray(i) * self.resolution
        y = self.origin[1] + np.asarray(j) * self.resolution
        if np.ndim(x) == 0 and np.ndim(y) == 0:
            return float(x), float(y)
        return x, y

    def in_bounds(self, j: Any, i: Any) -> Any:
        """Whether cell (j, i) lies inside the map."""
        ny, nx = self.shape
        return (np.asarray(j) >= 0) & (np.asarray(j) < ny) & (np.asarray(i) >= 0) & (np.asarray(i) < nx)

    def _lookup(self, layer: np.ndarray, x: Any, y: Any) -> Any:
        j, i = self.cell_of(x, y)
        ok = self.in_bounds(j, i)
        ny, nx = self.shape
        v = np.where(ok, layer[np.clip(j, 0, ny - 1), np.clip(i, 0, nx - 1)], np.nan)
        return float(v) if v.ndim == 0 else v

    def height_at(self, x: Any, y: Any) -> Any:
        """Fused height of the cell containing (x, y); NaN if unknown or off the map.

        Scalars give a float, arrays an array.
        """
        return self._lookup(self.height, x, y)

    def variance_at(self, x: Any, y: Any) -> Any:
        """Height variance of the cell containing (x, y); NaN off the map."""
        return self._lookup(self.variance, x, y)

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """World x (nx,) and y (ny,) of the cell centres."""
        ny, nx = self.shape
        return (self.origin[0] + np.arange(nx) * self.resolution,
                self.origin[1] + np.arange(ny) * self.resolution)

    # ------------------------------------------------------------------ evaluation
    def errors_against(self, terrain: "Terrain") -> np.ndarray:
        """Height error (map - truth) of every known cell, at cell centres."""
        known = np.isfinite(self.height)
        j, i = np.nonzero(known)
        cx, cy = self.center_of(j, i)
        truth = np.asarray(terrain.height_at(cx, cy))
        return self.height[j, i].astype(np.float64) - truth

    def rmse_against(self, terrain: "Terrain") -> float:
        """RMSE of known cells vs the true terrain height at cell centres (NaN if none)."""
        e = self.errors_against(terrain)
        return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")

    # ------------------------------------------------------------------ picture
    def to_png(
        self,
        path: str,
        footfalls: Iterable[Any] | None = None,
        path_xy: Iterable[Any] | None = None,
        scale: int = 3,
        hmin: float | None = None,
        hmax: float | None = None,
    ) -> None:
        """Write the coloured elevation (unknown grey, +x right, +y up) to ``path``.

        ``footfalls``: (x, y[, ...]) points drawn as red dots; ``path_xy``: body path
        drawn as a white polyline.  ``scale`` pixels per cell.
        """
        from PIL import Image, ImageDraw

        h = self.height
        known = np.isfinite(h)
        lo = float(np.nanmin(h)) if hmin is None and known.any() else (hmin or 0.0)
        hi = float(np.nanmax(h)) if hmax is None and known.any() else (hmax or 1.0)
        if hi <= lo:
            hi = lo + 1e-3
        t = np.clip((np.where(known, h, lo) - lo) / (hi - lo), 0.0, 1.0)
        rgb = _colormap(t)
        rgb[~known] = (128, 128, 128)
        img = Image.fromarray(rgb[::-1]).resize((self.shape[1] * scale, self.shape[0] * scale),
                                                Image.NEAREST)
        draw = ImageDraw.Draw(img)
        ny = self.shape[0]

        def px(x: float, y: float) -> tuple[float, float]:
            u = ((x - self.origin[0]) / self.resolution + 0.5) * scale
            v = (ny - 0.5 - (y - self.origin[1]) / self.resolution) * scale
            return u, v

        if path_xy is not None:
            pts = [px(float(q[0]), float(q[1])) for q in path_xy]
            if len(pts) >= 2:
                draw.line(pts, fill=(255, 255, 255), width=max(1, scale // 2))
        if footfalls is not None:
            rad = max(2, scale)
            for q in footfalls:
                u, v = px(float(q[0]), float(q[1]))
                draw.ellipse((u - rad, v - rad, u + rad, v + rad), fill=(230, 30, 30), outline=(0, 0, 0))
        draw.text((4, 4), f"{lo:.2f} .. {hi:.2f} m", fill=(255, 255, 255))
        img.save(path)


def _colormap(t: np.ndarray) -> np.ndarray:
    """Map values in [0, 1] to uint8 RGB (blue - cyan - green - yellow - brown)."""
    stops = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    colours = np.array([[30, 60, 160], [40, 170, 200], [60, 170, 70], [230, 210, 80], [150, 80, 40]],
                       dtype=np.float64)
    out = np.empty(t.shape + (3,), dtype=np.uint8)
    for c in range(3):
        out[..., c] = np.interp(t, stops, colours[:, c]).astype(np.uint8)
    return out
