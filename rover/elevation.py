"""World-fixed elevation map built from laser points, with per-cell uncertainty that means
what it says.

Every cell keeps a height estimate and its variance (a 1-D Kalman filter over scans), the
highest accepted point seen (the max-height layer) and, hidden (:class:`CellStats`), the
running moments of the points it accepted.  A scan is fused in one vectorised pass
(:meth:`ElevationMap.fuse`; the core is :func:`fuse_points_numpy`), the per-point work
being binning, one gather and the gate; the rest is per cell:

1. **binning.**  Each point goes to its cell (cells are centred on
   ``origin + (i, j) * res``).
2. **noise along the ray.**  A range error ``dr`` (``sigma_r = s0 + k r^2``) moves a point
   along its unit ray ``u``: by ``dr |u_z|`` in height and by ``dr |u_h|`` across the
   ground, and the horizontal part becomes a height error through the terrain's slope
   ``g`` along the beam.  So a cell's points get the height variance
   ``sigma_r^2 (|u_z| + g |u_h|)^2 + cell_sigma^2`` (at the cell's range and elevation
   angle; ``g`` is the larger one-sided height difference to the cell's neighbours along
   the beam, from the map, or from this scan's cell means where the map is unknown).  A
   steep beam on flat ground says much about the height (``|u_z|`` near 1, ``g`` near 0),
   a beam meeting a step riser head-on very little.
3. **cell assignment.**  Range noise pushes points over the edge of what the beam sees.
   A cell much sparser than one neighbour along the beam and much denser than the other
   (the near and far edge of the footprint, the start of a shadow) holds mostly such
   spilled points, a one-sided sample: biased.  A still-unknown cell with nothing known
   or kept one and two cells further along the beam is where the view ends (the far edge,
   a shadow behind a rock): the beam sees only its near part.  The points of both kinds
   of cell are dropped (the cell stays unknown or keeps its estimate).
4. **gate.**  Points in known cells are gated against the prior with the Mahalanobis
   distance ``|z - h| / sqrt(var_h + var_z) > gate`` (spikes, smeared points).
5. **fusion.**  The accepted points of a cell make ONE measurement by inverse-variance
   weighting (``np.bincount``).  Its variance is ``1 / W`` plus the cell's *excess
   spread*: how much more the points scatter than their independent (vertical) noise
   explains, beyond a significance margin (terrain inside the cell, mixed pixels at
   edges, the slope part of the noise).  That part is shared by all the points of the
   cell, so it is not divided by their number.  Then ONE Kalman update per cell.
6. **no false confidence from repetition.**  A scan from the same pose repeats the
   same sampling of the cell, the same mixed pixels and the same smearing: those errors
   are correlated from scan to scan.  So the reported variance never falls below the
   excess spread of *all* the points the cell has accepted (a per-cell floor from the
   running moments), nor below ``min_variance`` (a floor for the errors no spread shows).
7. **real changes are learned.**  A cell whose points are mostly gated scan after scan
   with mutually consistent values is re-initialised from them after ``reinit_after``
   such scans (a rock placed, a rock removed: moments and max layer start afresh).  While
   such a streak is open the cell reports the doubt in its variance (the squared gap
   between the map and the gated values, weighted by the streak's length), which the
   gate and the filter ignore; a lone spike is simply gated.  ``outlier_variance`` > 0
   adds the ETH ``elevation_mapping`` inflation of cells whose every point was gated
   (off by default: it lets a change in through the filter, mixed with the old
   evidence).

Unknown cells stay unknown: ``height``/``max_height`` NaN and ``variance`` inf.
Derived layers (slope, roughness, step) are computed lazily and cached until the next
fuse.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np
from scipy.ndimage import maximum_filter, minimum_filter, uniform_filter

if TYPE_CHECKING:  # pragma: no cover
    from tca.rover.terrain import Terrain

#: Default range-noise model, matching :class:`rover.laser.ScannerConfig`.
NOISE_SIGMA0 = 0.005
NOISE_K = 0.0008
#: Excess spread counts only beyond this many standard deviations of its noise-only value.
SPREAD_MARGIN = 1.5


@dataclass(eq=False)
class CellStats:
    """Hidden per-cell state beside height/variance/max, over flat cells ``0 .. ncell``.

    ``mom`` (ncell + 1, 5) float64: running sums over the points a cell accepted of
    ``w``, ``w z``, ``w z^2``, ``1`` and ``w var_v`` (the arguments of
    :func:`excess_variance`; ``w = 1 / var_z``, ``var_v`` the part of ``var_z`` that is
    independent from point to point).  ``rej``: consecutive scans in which the cell's
    points were mostly gated; ``rz``, ``rw``: weighted mean and weight of those gated
    points over the streak; ``doubt``: the variance such a streak adds to the reported
    variance, ``(rz - h)^2 rej / (rej + 1)`` (the cell is the map's height or the gated
    points', and the longer the streak the likelier the latter), kept out of the gate
    and the Kalman update.
    """

    mom: np.ndarray
    rej: np.ndarray
    rz: np.ndarray
    rw: np.ndarray
    doubt: np.ndarray

    @classmethod
    def empty(cls, size: int) -> "CellStats":
        return cls(mom=np.zeros((size, 5)), rej=np.zeros(size, dtype=np.int16),
                   rz=np.zeros(size), rw=np.zeros(size), doubt=np.zeros(size, dtype=np.float32))

    def clear(self) -> None:
        for a in (self.mom, self.rej, self.rz, self.rw, self.doubt):
            a.fill(0)


def excess_variance(w: np.ndarray, s: np.ndarray, q: np.ndarray, n: np.ndarray,
                    rho: np.ndarray | None = None) -> np.ndarray:
    """Per-point variance beyond a noise model, from weighted moments of ``n`` points.

    ``w, s, q`` are the sums of ``w_i``, ``w_i z_i``, ``w_i z_i^2`` with weights
    ``w_i = 1 / sigma_i^2``; ``rho`` the sum of ``w_i v_i`` for a baseline variance
    ``v_i <= sigma_i^2`` (default ``v_i = sigma_i^2``, i.e. ``rho = n``).  If the points
    scatter only by ``v_i`` the weighted sum of squared residuals ``q - s^2 / w`` has
    expectation about ``rho (n - 1) / n``; what exceeds it by more than
    :data:`SPREAD_MARGIN` of its standard deviations (``rho / n * sqrt(2 (n - 1))``), per
    unit weight and corrected for the degrees of freedom, is the variance every point
    shares on top of its own: ``tau^2 = n / (n - 1) * max(0, excess) / w``.  Zero for
    fewer than two points.
    """
    rho = n if rho is None else rho
    with np.errstate(invalid="ignore", divide="ignore"):
        dof = np.maximum(n - 1.0, 1.0)
        base = rho / np.maximum(n, 1.0)
        excess = q - s * s / w - base * (dof + SPREAD_MARGIN * np.sqrt(2.0 * dof))
        tau2 = np.maximum(excess, 0.0) / w * (n / dof)
    tau2[n < 2.0] = 0.0
    return tau2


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
    stats: CellStats | None = None,
    *,
    var_v: np.ndarray | None = None,
    per_cell: bool = False,
    counts: np.ndarray | None = None,
    hit: np.ndarray | None = None,
    sum_z: np.ndarray | None = None,
    spread_scale: float = 1.0,
    reinit_after: int = 3,
) -> tuple[int, int]:
    """Fuse per-point height measurements into flat map layers, in place.

    ``height``, ``variance``, ``max_height`` are flat float32 arrays of length
    ``ncell + 1``: the last element is a scratch cell that receives invalid points
    (``cells == ncell``) and is reset afterwards.  ``z`` (float32) are the point heights,
    ``var_z`` their variances: one per point, or with ``per_cell`` one per cell (indexed
    like ``height``; all points of a cell then share it, which saves most per-point work).

    Without ``stats`` this is a plain per-cell Kalman fusion with a Mahalanobis gate.  With
    ``stats`` (a :class:`CellStats` of the same length) the scan measurement of a cell
    carries the excess spread of its points, the variance is floored by the excess spread
    of everything the cell accepted (times ``spread_scale``), and a cell gated
    ``reinit_after`` scans in a row with consistent values is re-initialised.  The excess
    spread is measured over ``var_v`` (same layout as ``var_z``; default ``var_z``): the part
    of a point's variance that is independent noise.  The rest of ``var_z`` (the beam's
    horizontal error through the slope) weighs the points but, like the terrain inside
    the cell, repeats with the sampling pattern and is not averaged away.  ``counts``
    (points per cell, ``ncell + 1`` long), ``hit`` (the sorted cells with points) and, with
    ``per_cell``, ``sum_z`` (the float64 sum of the heights per cell), when the caller has
    them, save passes.  Returns ``(cells_updated, points_gated)``.
    """
    ncell = height.size - 1
    if hit is None or counts is None:
        counts = np.bincount(cells, minlength=ncell + 1)
        counts[ncell] = 0
        hit = np.flatnonzero(counts > 0)
        sum_z = None
    if stats is not None:
        # The filter works on the variance without the doubt of an open streak.
        variance[hit] -= stats.doubt[hit]
    dz = z - height[cells]
    # Mahalanobis gate against the prior.  A NaN prior (unknown cell, and the scratch
    # cell) compares False, so unknown cells are never gated.
    if per_cell:
        thr = np.empty(ncell + 1, dtype=np.float32)
        thr[hit] = np.float32(gate * gate) * (variance[hit] + var_z[hit])
        thr[ncell] = np.inf
        gated = dz * dz > thr[cells]
    else:
        gated = dz * dz > np.float32(gate * gate) * (variance[cells] + var_z)
    n_gated = int(np.count_nonzero(gated))
    if n_gated:
        acc_cells = cells.copy()
        acc_cells[gated] = ncell
        gcells = cells[gated]
    else:
        acc_cells = cells

    # The accepted points of every hit cell: weight W, weighted sum S, weighted sum of
    # squares Q, weighted baseline variance P, count N; and the gated weight Wg.
    z64 = z.astype(np.float64)
    if per_cell:
        wc = 1.0 / var_z[hit].astype(np.float64)
        if n_gated:
            ng = np.bincount(gcells, minlength=ncell + 1)[hit]
            gz = np.bincount(gcells, weights=z64[gated], minlength=ncell + 1)[hit]
        else:
            ng = gz = np.zeros(hit.size)
        N = counts[hit] - ng
        W = N * wc
        if sum_z is None:
            S = np.bincount(acc_cells, weights=z64, minlength=ncell + 1)[hit] * wc
        else:
            S = (sum_z[hit] - gz) * wc
        Q = np.bincount(acc_cells, weights=z64 * z64, minlength=ncell + 1)[hit] * wc if stats is not None else None
        P = N if var_v is None else N * (var_v[hit] * wc)
        Wg = ng * wc
    else:
        w = 1.0 / var_z.astype(np.float64)
        wz = w * z64
        W = np.bincount(acc_cells, weights=w, minlength=ncell + 1)[hit]
        S = np.bincount(acc_cells, weights=wz, minlength=ncell + 1)[hit]
        N = np.bincount(acc_cells, minlength=ncell + 1)[hit]
        Q = np.bincount(acc_cells, weights=wz * z64, minlength=ncell + 1)[hit] if stats is not None else None
        P = N if var_v is None else np.bincount(acc_cells, weights=w * var_v, minlength=ncell + 1)[hit]
        Wg = np.bincount(gcells, weights=w[gated], minlength=ncell + 1)[hit] if n_gated else np.zeros(hit.size)
    acc = W > 0.0
    touched = hit[acc]
    wt = W[acc]
    zm = S[acc] / wt
    vm = 1.0 / wt
    if stats is not None:
        assert Q is not None  # computed when stats are asked for
        mom = np.stack([wt, S[acc], Q[acc], N[acc].astype(np.float64), P[acc]], axis=1)
        vm += spread_scale * excess_variance(*mom.T)
    # One Kalman update per touched cell (float64 on the few touched cells).
    hp = height[touched].astype(np.float64)
    vp = variance[touched].astype(np.float64)
    unknown = ~np.isfinite(hp)
    hp[unknown] = 0.0
    vp[unknown] = 1.0                               # placeholder, replaced below
    gain = vp / (vp + vm)                           # K = P / (P + R); 1 for a new cell
    gain[unknown] = 1.0
    h_new = hp + gain * (zm - hp)
    v_new = (1.0 - gain) * vp
    v_new[unknown] = vm[unknown]
    if stats is not None:
        # Running moments of everything the cell accepted; their excess spread is a
        # floor that repeated scans (correlated errors) cannot average away.
        mom += stats.mom[touched]
        stats.mom[touched] = mom
        np.maximum(v_new, spread_scale * excess_variance(*mom.T), out=v_new)
        # Mostly accepted: a streak of gated scans ends, and its doubt.
        ends = touched[wt >= Wg[acc]]
        stats.rej[ends] = 0
        stats.doubt[ends] = 0.0
    height[touched] = h_new
    variance[touched] = np.maximum(v_new, min_variance)

    np.fmax.at(max_height, acc_cells, z)

    if n_gated:
        if stats is not None:
            maj = Wg > W
            if maj.any():
                mc = hit[maj]
                if per_cell:
                    zg = gz[maj] / ng[maj]
                else:
                    zg = np.bincount(gcells, weights=wz[gated], minlength=ncell + 1)[mc] / Wg[maj]
                _gated_streaks(height, variance, max_height, stats, mc, Wg[maj], zg, gcells, gated,
                               z, var_z, var_v, per_cell, gate, min_variance, spread_scale, reinit_after)
        if outlier_variance:
            # Cells whose every point was gated: inflate the variance (ETH-style).
            variance[hit[(Wg > 0.0) & ~acc]] += np.float32(outlier_variance)
    if stats is not None:
        variance[hit] += stats.doubt[hit]
    height[ncell] = np.nan
    variance[ncell] = np.inf
    max_height[ncell] = np.nan
    if stats is not None:
        stats.mom[ncell] = 0.0
        stats.rej[ncell] = 0
        stats.rw[ncell] = 0.0
        stats.doubt[ncell] = 0.0
    return int(touched.size), n_gated


def _gated_streaks(height: np.ndarray, variance: np.ndarray, max_height: np.ndarray, stats: CellStats,
                   mc: np.ndarray, wg: np.ndarray, zg: np.ndarray, gcells: np.ndarray, gated: np.ndarray, z: np.ndarray, var_z: np.ndarray,
                   var_v: np.ndarray | None, per_cell: bool, gate: float, min_variance: float,
                   spread_scale: float, reinit_after: int) -> None:
    """Streaks of mostly-gated scans ``mc`` (gated weight ``wg``, mean ``zg``); a cell is
    re-initialised from its gated points after ``reinit_after`` consistent ones.

    A scan's gated points of a cell are consistent with the streak so far when their
    weighted mean is within the gate of the streak's mean, or closer to it than half its
    distance to the map's height (the values agree with each other, not with the map).
    """
    ncell = height.size - 1
    rej = stats.rej[mc].astype(np.int64)
    rz = stats.rz[mc]
    rw = stats.rw[mc]
    hcur = height[mc].astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        tol = gate * np.sqrt(1.0 / wg + 1.0 / rw)
        d = np.abs(zg - rz)
        consistent = (rej > 0) & ((d <= tol) | (d < 0.5 * np.abs(zg - hcur)))
    rej = np.where(consistent, rej + 1, 1)
    rz = np.where(consistent, (rz * rw + zg * wg) / (rw + wg), zg)
    rw = np.where(consistent, rw + wg, wg)
    stats.rej[mc] = rej                              # mostly gated: the streak goes on
    stats.rz[mc] = rz
    stats.rw[mc] = rw
    stats.doubt[mc] = np.nan_to_num((rz - hcur) ** 2 * (rej / (rej + 1.0)), nan=0.0)
    re = rej >= reinit_after
    if not re.any():
        return
    rc = mc[re]
    # Re-initialise from this scan's gated points of those cells.
    mark = np.zeros(ncell + 1, dtype=bool)
    mark[rc] = True
    sel = mark[gcells]
    gc = gcells[sel]
    gz = z[gated][sel].astype(np.float64)
    if per_cell:
        gw = 1.0 / var_z[gc].astype(np.float64)
        gv = None if var_v is None else var_v[gc].astype(np.float64)
    else:
        gw = 1.0 / var_z[gated][sel].astype(np.float64)
        gv = None if var_v is None else var_v[gated][sel].astype(np.float64)
    mom = np.empty((rc.size, 5))
    mom[:, 0] = np.bincount(gc, weights=gw, minlength=ncell + 1)[rc]
    mom[:, 1] = np.bincount(gc, weights=gw * gz, minlength=ncell + 1)[rc]
    mom[:, 2] = np.bincount(gc, weights=gw * gz * gz, minlength=ncell + 1)[rc]
    mom[:, 3] = np.bincount(gc, minlength=ncell + 1)[rc]
    mom[:, 4] = mom[:, 3] if gv is None else np.bincount(gc, weights=gw * gv, minlength=ncell + 1)[rc]
    tau2 = spread_scale * excess_variance(*mom.T)
    height[rc] = mom[:, 1] / mom[:, 0]
    variance[rc] = np.maximum(1.0 / mom[:, 0] + tau2, min_variance)
    stats.mom[rc] = mom
    stats.rej[rc] = 0
    stats.rw[rc] = 0.0
    stats.doubt[rc] = 0.0
    max_height[rc] = np.nan
    np.fmax.at(max_height, gc, z[gated][sel])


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
    grid points.  The noise model and the variance floors are described in the module
    docstring: ``noise_sigma0``, ``noise_k`` the range noise; ``cell_sigma`` a small std
    added to every point (default 2 % of a cell); ``spread_scale`` weighs the excess
    spread; ``reinit_after`` the consistent, mostly-gated scans that re-initialise a cell;
    ``drop_spill`` turns the cell-assignment rules (step 3) on, ``spill_ratio`` their
    density ratio; ``min_variance`` the variance floor.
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
        outlier_variance: float = 0.0,
        min_variance: float = 1e-6,
        roughness_window: int = 5,
        step_window: int = 3,
        spread_scale: float = 1.0,
        reinit_after: int = 3,
        drop_spill: bool = True,
        spill_ratio: float = 0.3,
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
        #: std added to every point's height variance (small: the terrain inside a cell
        #: is measured by the excess spread instead)
        self.cell_sigma = 0.02 * self.resolution if cell_sigma is None else float(cell_sigma)
        self.outlier_variance = float(outlier_variance)
        self.min_variance = float(min_variance)
        self.roughness_window = int(roughness_window)
        self.step_window = int(step_window)
        self.spread_scale = float(spread_scale)
        self.reinit_after = int(reinit_after)
        self.drop_spill = bool(drop_spill)
        self.spill_ratio = float(spill_ratio)
        n = ny * nx
        # One extra scratch element at the end of each flat buffer (see fuse_points_numpy).
        self._h = np.full(n + 1, np.nan, dtype=np.float32)
        self._v = np.full(n + 1, np.inf, dtype=np.float32)
        self._m = np.full(n + 1, np.nan, dtype=np.float32)
        self._stats = CellStats.empty(n + 1)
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

    def point_variance(self, points: np.ndarray, sensor_origin: np.ndarray) -> np.ndarray:
        """Height variance the map gives each point ``(N, 3)`` seen from ``sensor_origin``.

        Range noise along the ray, projected to height by the beam's inclination and, for
        its horizontal part, by the slope of the current map along the beam (see the
        module docstring); the points of one cell share one value.  What :meth:`fuse`
        uses before the gate (whether or not it would drop the point); NaN off the map.
        """
        pt = np.asarray(points, dtype=np.float64).T.astype(np.float32)
        prep = self._prepare(pt, np.asarray(sensor_origin, dtype=np.float64), drop=False)
        var = prep["var_z"][prep["cells"]].astype(np.float64)
        var[prep["cells"] == self.shape[0] * self.shape[1]] = np.nan
        return var

    def _prepare(self, pt: np.ndarray, origin: np.ndarray, drop: bool = True) -> dict[str, Any]:
        """Cells of (3, N) float32 points, per-cell height variances, dropped spill cells."""
        ny, nx = self.shape
        ncell = ny * nx
        f32 = np.float32
        x, y, z = pt[0], pt[1], pt[2]
        inv = f32(1.0 / self.resolution)
        fi = (x - f32(self.origin[0])) * inv + f32(0.5)
        fj = (y - f32(self.origin[1])) * inv + f32(0.5)
        inside = (fi >= 0.0) & (fi < nx) & (fj >= 0.0) & (fj < ny) & np.isfinite(z)
        with np.errstate(invalid="ignore"):
            cells = fj.astype(np.intp) * nx + fi.astype(np.intp)
        cells[~inside] = ncell
        n_inside = int(np.count_nonzero(inside))

        # Everything else is per cell, on the cells this scan hits (thousands, not 100k).
        cnt = np.bincount(cells, minlength=ncell + 1)
        cnt[ncell] = 0
        t = np.flatnonzero(cnt > 0)
        prov = self._h
        s = origin.reshape(3)
        tj, ti = np.divmod(t, nx)
        ex = self.origin[0] + ti * self.resolution - s[0]
        ey = self.origin[1] + tj * self.resolution - s[1]
        rh = np.hypot(ex, ey)
        h0 = prov[t].astype(np.float64)
        new = np.isnan(h0)
        sz = np.bincount(cells, weights=z.astype(np.float64), minlength=ncell + 1)
        if new.any():
            # Provisional heights where the map is still unknown: this scan's cell means,
            # so a first look at a step edge already knows the edge.
            tn = t[new]
            prov = self._h.copy()
            prov[tn] = sz[tn] / cnt[tn]
            h0[new] = prov[tn]
        ez = np.abs(h0 - s[2])

        # Range noise along the ray: dz = dr (|u_z| + g |u_h|), at the cell's geometry.
        r2 = rh * rh + ez * ez
        q = (self.noise_sigma0 + self.noise_k * r2) / np.maximum(np.sqrt(r2), 1e-6)   # sigma_r / r
        av = q * ez
        c2 = self.cell_sigma * self.cell_sigma
        var_v = np.empty(ncell + 1, dtype=f32)
        var_v[t] = av * av + c2

        # The slope along the beam, from the neighbours one cell away towards and away
        # from the sensor: the larger one-sided height difference beyond its noise (the
        # map's variance; for this scan's means, the vertical noise over the count), so
        # noisy flat ground shows (almost) no slope and a step edge all of its rise.
        with np.errstate(invalid="ignore", divide="ignore"):
            ux = np.where(rh > 1e-9, ex / rh, 1.0)
            uy = np.where(rh > 1e-9, ey / rh, 0.0)
        di = np.rint(ux).astype(np.intp)
        dj = np.rint(uy).astype(np.intp)
        ia, ja, ib, jb = ti + di, tj + dj, ti - di, tj - dj
        ina = (ia >= 0) & (ia < nx) & (ja >= 0) & (ja < ny)
        inb = (ib >= 0) & (ib < nx) & (jb >= 0) & (jb < ny)
        ca = np.where(ina, ja * nx + ia, ncell)          # away from the sensor
        cb = np.where(inb, jb * nx + ib, ncell)          # towards the sensor
        pvar = self._v
        if new.any():
            pvar = self._v.copy()
            pvar[tn] = var_v[tn] / cnt[tn]
        v0 = pvar[t]
        with np.errstate(invalid="ignore"):
            # NaN for unknown or off-map neighbours, ignored by fmax; 0 if neither.
            da = np.abs(prov[ca] - h0) - np.sqrt(pvar[ca] + v0)
            db = np.abs(h0 - prov[cb]) - np.sqrt(pvar[cb] + v0)
            g = np.fmax(da, db)
        g[~(g > 0.0)] = 0.0
        g /= self.resolution * np.sqrt(di * di + dj * dj)
        az = av + q * g * rh
        var_z = np.empty(ncell + 1, dtype=f32)
        var_z[t] = az * az + c2
        var_z[ncell] = var_v[ncell] = 1.0

        # Spill boundary: a cell much sparser than one neighbour along the beam and much
        # denser than the other holds mostly points that range noise pushed over the edge
        # of what the beam sees (the near and far edge of the footprint, the start of a
        # shadow): their heights are a one-sided, biased sample.  And a still-unknown
        # cell with nothing known or kept one and two cells further along the beam is
        # where the beam's view ends (the far edge, a shadow): it sees only the near part
        # of the cell, a biased sample of a sloping cell.  Both are dropped.
        dropped = 0
        if drop and self.drop_spill and t.size:
            nc = cnt[t]
            na = np.where(ina, cnt[ca], nc)
            nb = np.where(inb, cnt[cb], nc)
            a = self.spill_ratio
            drop_t = (nc < a * np.maximum(na, nb)) & (np.minimum(na, nb) < a * nc)
            if new.any():
                seen = np.isfinite(self._h)
                seen[t[~drop_t]] = True
                seen[ncell] = True                       # off the map: no evidence
                ia2, ja2 = ti + 2 * di, tj + 2 * dj
                in2 = (ia2 >= 0) & (ia2 < nx) & (ja2 >= 0) & (ja2 < ny)
                ca2 = np.where(in2, ja2 * nx + ia2, ncell)
                drop_t |= new & ~seen[ca] & ~seen[ca2]
            if drop_t.any():
                gone = t[drop_t]
                dropped = int(cnt[gone].sum())
                remap = np.arange(ncell + 1)
                remap[gone] = ncell
                cells = remap[cells]
                cnt[gone] = 0
                t = t[~drop_t]
        return {"cells": cells, "var_z": var_z, "var_v": var_v, "points": n_inside, "dropped": dropped,
                "counts": cnt, "hit": t, "sum_z": sz}

    def fuse(self, points: np.ndarray, sensor_origin: np.ndarray) -> dict[str, Any]:
        """Fuse a world-frame point cloud ``(N, 3)`` seen from ``sensor_origin``.

        Returns ``{"points": points inside the map, "cells_updated", "gated": points
        rejected by the Mahalanobis gate, "dropped": points dropped on a spill boundary,
        "ms": wall time}``.
        """
        t0 = time.perf_counter()
        p = np.asarray(points)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError("points must be (N, 3)")
        # One pass: contiguous float32 columns (column access on (N, 3) is strided).
        pt = p.T.astype(np.float32)
        prep = self._prepare(pt, np.asarray(sensor_origin, dtype=np.float64))
        updated, gated = fuse_points_numpy(
            self._h, self._v, self._m, prep["cells"], pt[2], prep["var_z"], self.gate,
            self.outlier_variance, self.min_variance, self._stats, var_v=prep["var_v"], per_cell=True,
            counts=prep["counts"], hit=prep["hit"], sum_z=prep["sum_z"],
            spread_scale=self.spread_scale, reinit_after=self.reinit_after,
        )
        self._layers = None
        self.scans_fused += 1
        return {
            "points": prep["points"],
            "cells_updated": updated,
            "gated": gated,
            "dropped": prep["dropped"],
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
        self._stats.clear()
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
        title: str | None = None,
    ) -> None:
        """Write the elevation map to ``path`` (matplotlib, see :func:`rover.plots.elevation_png`).

        Axes in metres (+x right, +y up), a colour bar of height (m), unknown cells grey,
        a scale bar; ``footfalls``: (x, y[, ...]) points drawn as red dots; ``path_xy``: the
        body path as a white line; ``scale``: at least this many pixels per cell.
        """
        from tca.rover.plots import elevation_png

        elevation_png(path, self.height, self.origin, self.resolution, footfalls=footfalls, path_xy=path_xy,
                      scale=scale, hmin=hmin, hmax=hmax, title=title)
