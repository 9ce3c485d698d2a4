"""The pictures the testbeds write are valid PNGs of a sensible size, and not blank."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tca.rover.elevation import ElevationMap


def _check_png(path: Path, min_w: int, min_h: int) -> np.ndarray:
    """Assert ``path`` is a PNG at least ``min_w`` x ``min_h`` (and at most 4000 px a side) with content."""
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    img = Image.open(path)
    img.verify()
    img = Image.open(path).convert("RGB")
    w, h = img.size
    assert min_w <= w <= 4000 and min_h <= h <= 4000, f"{path}: {w}x{h} px"
    px = np.asarray(img)
    assert px.std() > 10, f"{path} looks blank (pixel std {px.std():.1f})"
    assert len(np.unique(px.reshape(-1, 3), axis=0)) > 50, f"{path} has too few colours to be a picture"
    return px


def test_map_png_readable(tmp_path: Path) -> None:
    m = ElevationMap((0.0, 10.0, -2.0, 2.0), resolution=0.05)
    j, i = np.mgrid[0:m.shape[0], 0:m.shape[1]]
    h = (0.1 * np.sin(i / 7.0) + 0.05 * np.cos(j / 5.0)).astype(np.float32)
    h[:, :20] = np.nan
    m._h[:-1] = h.ravel()
    out = tmp_path / "map.png"
    m.to_png(str(out), footfalls=[(x, 0.5 * (-1) ** k) for k, x in enumerate(np.arange(1.0, 9.0, 0.5))],
             path_xy=[(x, 0.0) for x in np.linspace(1.0, 9.0, 30)], title="test map: terrain synthetic, seed 0")
    px = _check_png(out, 900, 200)
    assert ((px[..., 0] > 200) & (px[..., 1] < 60) & (px[..., 2] < 60)).any()  # red footfalls
    assert (px == 128).all(axis=-1).any()                                      # grey unknown cells


def test_paths_png_readable(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from tca.hero.plots import draw_paths

    path = [[t, 1.0 + 0.05 * t, 2.5 + 0.02 * t, "cup1" if t < 40 else "recharge"] for t in range(80)]
    sim = {"scenario": "test", "seed": 3, "cups_total": 1, "cups_delivered": 1, "printout_delivered": False,
           "collisions": 0, "battery_min": 0.4, "sim_time_s": 80.0, "path": path,
           "objects": [{"kind": "bin", "x": 0.2, "y": 4.5, "size": [0.4, 0.4]},
                       {"kind": "cup", "x": 0.2, "y": 4.5, "size": [0.1, 0.1]}],
           "applied": [{"kind": "add_cup", "t": 0, "args": {"x": 3.0, "y": 1.6}},
                       {"kind": "add_obstacle", "t": 20, "args": {"x": 5.0, "y": 4.0, "size": 0.4}},
                       {"kind": "door", "t": 30, "args": {"open": False}}],
           "records": [{"t": 1, "beat": "cups_spotted", "data": {"cups": [{"id": 1, "x": 3.0, "y": 1.6}]}}]}
    out = tmp_path / "paths.png"
    draw_paths(sim, out)
    _check_png(out, 600, 500)
