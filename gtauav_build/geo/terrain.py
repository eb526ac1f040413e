"""Terrain: ground heights under the camera, and where camera rays meet them (docs/terrain.md).

A :class:`Terrain` gives z(x, y) in metres of the dataset's CRS (heights above
its own vertical datum). Flat ground is z = 0 everywhere; a DEM (any GeoTIFF,
any CRS) is read once over the area a command needs, in its own cells, and
sampled bilinearly at points taken to its CRS with pyproj (never resampled
through GDAL's warper, whose approximate transformer moves a plane's heights
by centimetres).

A ray's march starts where it comes down to the terrain's highest point. On a
DEM in the dataset's CRS it is then met with the bilinear surface exactly
(geo/march_grid.py, geo/heightfield.py: a walk down a pyramid of maximum heights
and each patch solved in closed form). Elsewhere (a DEM in another CRS) it is
sphere-traced: the grid bounds its own slope, so a step as long as the clearance
over (descent + slope x sideways speed) never passes below the ground, and a ray
within TOLERANCE of it has met it. A surface with no known slope bound is
stepped as its clearance allows for slopes up to 45 degrees, at most half a cell
sideways, and the first step below the ground is bisected.

The camera's height follows each pose's altitude reference (``alt_ref``):
``agl`` above the ground under the camera (the default, and the only one flat
ground can honour), ``asl`` above the DEM's vertical datum, ``takeoff`` above
the take-off point (DJI's RelativeAltitude), whose ground height comes from a
``takeoff_elevation`` column or from the DEM at ``takeoff_x, takeoff_y``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..log import get_logger
from ..tables.images import check_declared_raster, require_regular
from .camera import pixel_rays
from .crs import lonlat_to_dataset
from .ray_status import BELOW, FAR, GRAZING, HIT, LOST, REASONS, UNCOVERED, UP

ALT_REFS = ("agl", "asl", "takeoff")
MAX_DEM_PIXELS = 64_000_000  # a DEM window past this is read at a coarser resolution (with a warning)
BISECTIONS = 40  # a bracket of one step shrinks 2^40-fold: far below a millimetre
MAX_STEPS = 4000
DEGREE_M = 111_320.0  # metres in a degree of latitude
TOLERANCE = 1e-4  # metres: a ray this close above the ground on a terrain of known slope has met it
SLOPE_BLOCK = 16  # DEM cells a side of the blocks whose own slope bound the ray marcher uses


class Terrain:
    """Ground heights in metres of the dataset's CRS; NaN where the terrain is not known."""

    res: float = 1.0  # the surface's sampling step, metres: rays never step farther than half of it sideways

    def height(self, x, y) -> np.ndarray:
        """z at points (x, y), arrays of one shape."""
        raise NotImplementedError

    def top(self) -> float | None:
        """No point of the surface is higher than this (None: not known)."""
        return None

    def max_slope(self) -> float | None:
        """No slope of the surface is steeper than this, metres per metre (None: not known)."""
        return None


@dataclass
class FlatTerrain(Terrain):
    """Flat ground at height ``z``."""

    z: float = 0.0
    res: float = float("inf")

    def height(self, x, y) -> np.ndarray:
        """``z`` everywhere."""
        return np.full(np.broadcast(np.asarray(x), np.asarray(y)).shape, float(self.z))

    def top(self) -> float:
        """``z``."""
        return float(self.z)

    def max_slope(self) -> float:
        """0."""
        return 0.0


@dataclass
class FunctionTerrain(Terrain):
    """An analytic surface z = f(x, y) (tests, synthetic worlds), sampled at step ``res``."""

    f: object
    res: float = 1.0
    slope: float | None = None  # a bound on the slope, when known: then rays take longer safe steps

    def max_slope(self) -> float | None:
        """``slope``."""
        return self.slope

    def height(self, x, y) -> np.ndarray:
        """f(x, y)."""
        return np.asarray(self.f(np.asarray(x, np.float64), np.asarray(y, np.float64)), np.float64)


@dataclass
class GridTerrain(Terrain):
    """A north-up grid of heights (row 0 north), sampled bilinearly between cell centres (the edge cells' own
    heights in the outer half cells); NaN off the grid.

    The grid is in its own CRS (a DEM's); ``to_grid(x, y)``, when given, takes the dataset's coordinates to
    it (pyproj), so the DEM is never resampled: its own cells are interpolated at each point.
    """

    z: np.ndarray  # (rows, cols) float64, NaN where the DEM has no data
    x0: float  # west edge, grid units
    y0: float  # north edge
    cell_x: float  # cell width, grid units
    cell_y: float  # cell height
    res: float = 1.0  # cell size in metres on the ground (the ray marcher's step)
    to_grid: object = None  # (x, y) of the dataset -> (x, y) of the grid; None when they are one CRS
    source: str = "DEM"
    cell_m: tuple[float, float] | None = None  # the cells' shortest ground width and height, metres

    def height(self, x, y) -> np.ndarray:
        """Bilinear heights; NaN where a needed cell is off the grid or has no data."""
        if _compiled_grid(self):
            from .march_grid import heights

            return heights(self, x, y)
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        if self.to_grid is not None:
            x, y = (np.asarray(a, np.float64).reshape(x.shape) for a in self.to_grid(x, y))
        c = (x - self.x0) / self.cell_x - 0.5  # cell-centre coordinates
        r = (self.y0 - y) / self.cell_y - 0.5
        rows, cols = self.z.shape
        inside = (c >= -0.5) & (r >= -0.5) & (c <= cols - 0.5) & (r <= rows - 0.5)  # the outer half cells: the edge's
        c, r = np.where(inside, c, 0.0), np.where(inside, r, 0.0)  # NaN and far points index nothing
        ci = np.clip(np.floor(c), 0, max(cols - 2, 0)).astype(np.int64)
        ri = np.clip(np.floor(r), 0, max(rows - 2, 0)).astype(np.int64)
        fc, fr = np.clip(c - ci, 0.0, 1.0), np.clip(r - ri, 0.0, 1.0)
        # flat indices into the grid: one gather each for the four corners (2-d fancy indexing is slower)
        z = self.z.reshape(-1)
        i00 = ri * cols + ci
        i01 = i00 + (cols > 1)
        i10 = i00 + cols * (rows > 1)
        i11 = i10 + (cols > 1)
        top = z.take(i00) * (1 - fc) + z.take(i01) * fc
        bottom = z.take(i10) * (1 - fc) + z.take(i11) * fc
        return np.where(inside, top * (1 - fr) + bottom * fr, np.nan)

    def top(self) -> float | None:
        """The highest cell (bilinear interpolation never passes it)."""
        if not hasattr(self, "_top"):
            finite = self.z[np.isfinite(self.z)]
            self._top = float(finite.max()) if finite.size else None
        return self._top

    def all_finite(self) -> bool:
        """Whether every height is a number far inside float64's range: then the bilinear height is a number
        wherever the grid covers a point (computed once)."""
        if not hasattr(self, "_all_finite"):
            self._all_finite = bool(np.all(np.abs(self.z) < 1e300))
        return self._all_finite

    def slope_near(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float] | None:
        """A slope bound that holds within ``reach`` metres (sideways) of each point, or None when the grid is in
        another CRS (the global :meth:`max_slope` serves then).

        Args:
            x, y: points of the dataset's CRS (the grid's own).

        Returns:
            (the steepest gradient of the 3 x 3 blocks of SLOPE_BLOCK cells around each point's block, the
            reach: one block's ground width); None also for a grid of a single row or column.
        """
        if self.to_grid is not None or min(self.z.shape) < 2:
            return None
        blocks = self._block_slopes()
        c = ((np.asarray(x) - self.x0) / self.cell_x - 0.5) // SLOPE_BLOCK  # the cell square's block
        r = ((self.y0 - np.asarray(y)) / self.cell_y - 0.5) // SLOPE_BLOCK
        ci = np.clip(np.nan_to_num(c), 0, blocks.shape[1] - 1).astype(np.int64)
        ri = np.clip(np.nan_to_num(r), 0, blocks.shape[0] - 1).astype(np.int64)
        return blocks[ri, ci], SLOPE_BLOCK * min(self.cell_x, self.cell_y)

    def _block_slopes(self) -> np.ndarray:
        """Per block of SLOPE_BLOCK x SLOPE_BLOCK interpolation squares (between cell centres), the steepest
        bilinear gradient of it and its 8 neighbours (1% added, as in max_slope)."""
        if not hasattr(self, "_blocks"):
            z = self.z
            gx = np.abs(np.diff(z, axis=1)) / self.cell_x
            gy = np.abs(np.diff(z, axis=0)) / self.cell_y
            gx = np.fmax(gx[:-1], gx[1:])  # a square's steepest edge along each axis
            gy = np.fmax(gy[:, :-1], gy[:, 1:])
            square = np.nan_to_num(1.01 * np.hypot(gx, gy), nan=0.0)
            b = SLOPE_BLOCK
            rows, cols = -(-square.shape[0] // b), -(-square.shape[1] // b)
            padded = np.zeros((rows * b, cols * b))
            padded[: square.shape[0], : square.shape[1]] = square
            block = padded.reshape(rows, b, cols, b).max(axis=(1, 3))
            grown = np.pad(block, 1, mode="edge")
            self._blocks = np.max([grown[i:i + rows, j:j + cols] for i in range(3) for j in range(3)], axis=0)
        return self._blocks

    def max_pyramid(self) -> tuple:
        """geo/heightfield.py's pyramid of maximum heights (built once)."""
        if not hasattr(self, "_pyramid"):
            from .heightfield import max_pyramid

            self._pyramid = max_pyramid(self.z)
        return self._pyramid

    def max_slope(self) -> float:
        """The steepest gradient bilinear interpolation can have: the largest height step between neighbouring
        cells along each axis over the cell's ground size, combined (1% added for the projection's scale)."""
        if not hasattr(self, "_slope"):
            wx, wy = self.cell_m or (self.cell_x, self.cell_y)
            gx = np.nanmax(np.abs(np.diff(self.z, axis=1)), initial=0.0) / wx
            gy = np.nanmax(np.abs(np.diff(self.z, axis=0)), initial=0.0) / wy
            self._slope = 1.01 * float(np.hypot(gx, gy))
        return self._slope


def open_dem(path: Path, crs_wkt: str | None, bounds: tuple[float, float, float, float],
             max_pixels: int = MAX_DEM_PIXELS, margin: float = 0.0) -> GridTerrain:
    """A DEM's heights over ``bounds`` of the dataset's CRS.

    Args:
        path: the DEM, any GeoTIFF rasterio reads, in any CRS (or, for a dataset in a local metric frame, in
            that frame with no CRS); its first band holds heights in metres.
        crs_wkt: the dataset's CRS (None: a local metric frame).
        bounds: (minx, miny, maxx, maxy) metres: the area the command needs; a margin of two cells is added.
        max_pixels: past this many cells the window is read at a coarser resolution (with a warning).
        margin: metres around ``bounds`` also read where the DEM has them (footprints reach past a map's edge);
            only ``bounds`` must be covered.

    Returns:
        The GridTerrain: the DEM's own cells over the area, sampled through pyproj from the dataset's CRS.

    Raises:
        InputError: the file is not a raster, has a CRS where the dataset has none (or the reverse), or does
            not cover ``bounds``.
    """
    import rasterio
    from rasterio.enums import Resampling
    from rasterio.windows import Window, from_bounds

    path = Path(path)
    require_regular(path, "elevation model")
    with rasterio.open(path) as src:
        check_declared_raster(path, src.width, src.height, 1, np.dtype(src.dtypes[0]).itemsize, "elevation model")
        if (src.crs is None) != (crs_wkt is None):
            raise InputError(f"{path}: {'has no CRS' if src.crs is None else 'has a CRS'} but the dataset "
                             f"{'has one' if crs_wkt else 'is in a local metric frame'}; give a DEM in the "
                             "dataset's frame")
        to_grid, metres = _transformer(crs_wkt, src.crs, bounds)
        minx, miny, maxx, maxy = _grid_bounds(bounds, to_grid)
        left, bottom, right, top = src.bounds
        cx, cy = abs(src.transform.a), abs(src.transform.e)
        slack = 1e-6 * max(cx, cy)  # a DEM cut to the map's own edges covers it
        if minx < left - slack or maxx > right + slack or miny < bottom - slack or maxy > top + slack:
            raise InputError(
                f"{path}: covers [{left:.6g}, {bottom:.6g}, {right:.6g}, {top:.6g}] but the area needed is "
                f"[{minx:.6g}, {miny:.6g}, {maxx:.6g}, {maxy:.6g}] (in the DEM's CRS); give a DEM that covers "
                "the map")
        # two cells (and the margin) around it, as far as the DEM reaches
        wx0, wy0, wx1, wy1 = _grid_bounds((bounds[0] - margin, bounds[1] - margin, bounds[2] + margin,
                                           bounds[3] + margin), to_grid) if margin > 0 else (minx, miny, maxx, maxy)
        minx, miny = max(min(minx, wx0) - 2 * cx, left), max(min(miny, wy0) - 2 * cy, bottom)
        maxx, maxy = min(max(maxx, wx1) + 2 * cx, right), min(max(maxy, wy1) + 2 * cy, top)
        w = from_bounds(minx, miny, maxx, maxy, src.transform)  # whole cells around the area
        c0, r0 = int(np.floor(w.col_off)), int(np.floor(w.row_off))
        win = Window(c0, r0, int(np.ceil(w.col_off + w.width)) - c0, int(np.ceil(w.row_off + w.height)) - r0)
        rows, cols = max(2, int(win.height)), max(2, int(win.width))
        shrink = max(1.0, float(np.sqrt(rows * cols / max_pixels)))
        shape = (max(2, int(rows / shrink)), max(2, int(cols / shrink)))
        z = src.read(1, window=win, out_shape=shape, masked=True, resampling=Resampling.bilinear)
        wt = src.window_transform(win)
    cell_x, cell_y = abs(wt.a) * cols / shape[1], abs(wt.e) * rows / shape[0]
    if shrink > 1:
        get_logger("terrain").warning(f"{path}: read {shrink:.1f}x coarser than its own cells (the area would "
                                      f"hold {rows * cols / 1e6:.0f} Mpx of it)")
    heights = np.ma.filled(z.astype(np.float64), np.nan)
    if not np.isfinite(heights).any():
        raise InputError(f"{path}: has no heights over the area needed (every cell there is NaN or nodata); give a "
                         "DEM with heights over the map")
    lat = max(abs(wt.f), abs(wt.f - cell_y * shape[0]))  # a geographic grid: its cells narrow towards the poles
    wide = metres * (np.cos(np.radians(min(lat, 89.0))) if metres == DEGREE_M else 1.0)
    return GridTerrain(heights, float(wt.c), float(wt.f), cell_x, cell_y, res=min(cell_x * wide, cell_y * metres),
                       to_grid=to_grid, source=str(path), cell_m=(cell_x * wide, cell_y * metres))


def _transformer(crs_wkt, dem_crs, bounds):
    """(dataset -> DEM coordinates or None when one CRS, metres per DEM unit near ``bounds``)."""
    if dem_crs is None:
        return None, 1.0
    from pyproj import CRS, Transformer

    dst, here = CRS.from_user_input(dem_crs.to_wkt()), CRS.from_wkt(crs_wkt)
    if dst.equals(here, ignore_axis_order=True):
        return None, 1.0
    t = Transformer.from_crs(here, dst, always_xy=True)
    metres = 1.0
    if dst.is_geographic:  # a degree of latitude (a degree of longitude is shorter by cos(lat))
        metres = DEGREE_M
    elif dst.axis_info and dst.axis_info[0].unit_conversion_factor:
        metres = dst.axis_info[0].unit_conversion_factor
    return t.transform, metres


def _grid_bounds(bounds, to_grid):
    """``bounds`` in the DEM's coordinates (densified edges, so a curved edge is covered)."""
    if to_grid is None:
        return bounds
    minx, miny, maxx, maxy = bounds
    s = np.linspace(0.0, 1.0, 21)
    xs = np.concatenate([minx + s * (maxx - minx), np.full(21, maxx), maxx - s * (maxx - minx), np.full(21, minx)])
    ys = np.concatenate([np.full(21, miny), miny + s * (maxy - miny), np.full(21, maxy), maxy - s * (maxy - miny)])
    gx, gy = to_grid(xs, ys)
    return float(np.min(gx)), float(np.min(gy)), float(np.max(gx)), float(np.max(gy))




@dataclass
class Hits:
    """Where rays meet the terrain: ground points (M, 2), their heights (M,), and how each ray's march ended."""

    xy: np.ndarray
    z: np.ndarray
    status: np.ndarray  # (M,) int8: HIT, or the code of why the ray has no ground point

    @property
    def ok(self) -> np.ndarray:
        """Rays that hit."""
        return self.status == HIT

    @property
    def reason(self) -> np.ndarray:
        """(M,) object: None where the ray hit, else why not."""
        return REASONS[self.status]


def cast_rays(origins: np.ndarray, dirs: np.ndarray, terrain: Terrain, max_range: float,
              bisections: int = BISECTIONS, tol: float = TOLERANCE) -> Hits:
    """The first point where each ray meets the terrain.

    Args:
        origins: (M, 3) camera positions (x, y, z), metres.
        dirs: (M, 3) ray directions (any length), world frame (x east, y north, z up).
        terrain: the surface.
        max_range: metres; a ray that has not met the ground this far from its camera (horizontally) misses.
        bisections: halvings of the bracket the first step below the ground leaves.
        tol: metres; on a terrain whose slope is bounded, a ray this close above it has met it.

    Returns:
        Hits; a ray pointing up or level, one that passes ``max_range``, or one that leaves the terrain's
        coverage first (NaN heights) has a reason instead.
    """
    o = np.asarray(origins, np.float64).reshape(-1, 3)
    d = np.asarray(dirs, np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    m = len(o)
    hxy = np.hypot(d[:, 0], d[:, 1])
    with np.errstate(divide="ignore"):
        t_max = np.where(hxy > 0, max_range / hxy, np.inf)
    if _compiled_grid(terrain):
        from .march_grid import cast

        xyz, status = cast(o, d, t_max, terrain)  # exact: tol and bisections are the march's
        return Hits(xyz[:, :2], xyz[:, 2], status)
    status = np.where(d[:, 2] >= 0, UP, HIT).astype(np.int8)
    t, c = _start(o, d, t_max, terrain, status)
    t_hit = np.zeros(m)
    idx = np.flatnonzero(status == HIT)
    t_hit[idx], status[idx] = _march(o[idx], d[idx], t[idx], c[idx], t_max[idx], hxy[idx], terrain, tol, bisections)
    ok = status == HIT
    xy = np.full((m, 2), np.nan)
    z = np.full(m, np.nan)
    p = o[ok] + t_hit[ok, None] * d[ok]
    xy[ok], z[ok] = p[:, :2], p[:, 2]
    return Hits(xy, z, status)


def cast_view(rot: np.ndarray, origin, intrinsics, width: int, height: int, terrain: Terrain, max_range: float,
              bisections: int = BISECTIONS, tol: float = TOLERANCE) -> Hits:
    """:func:`cast_rays` of every pixel centre (u + 1/2, v + 1/2) of one view, in row-major order.

    Args:
        rot: (3, 3) the camera -> world rotation (geo/camera.rotation).
        origin: the camera's (x, y, z).
        intrinsics: (fx, fy, cx, cy), pixels of this view's size.
        width, height: the view's size.
        terrain: the surface.
        max_range, bisections, tol: as cast_rays.

    Returns:
        Hits of width * height rays. On a DEM grid in the dataset's CRS the rays are made inside the compiled march
        (no per-pixel direction arrays); they equal geo/camera.pixel_rays turned by ``rot`` to the last bit or two.
    """
    xyz, status = cast_view_xyz(rot, origin, intrinsics, width, height, terrain, max_range, bisections, tol)
    return Hits(xyz[:, :2], xyz[:, 2], status)


def cast_view_xyz(rot: np.ndarray, origin, intrinsics, width: int, height: int, terrain: Terrain, max_range: float,
                  bisections: int = BISECTIONS, tol: float = TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """:func:`cast_view`'s ground points as one (width * height, 3) array of x, y, z (NaN where a ray has none) and
    its status codes: the array the compiled march writes, not copied.

    Args:
        rot, origin, intrinsics, width, height, terrain, max_range, bisections, tol: as cast_view.

    Returns:
        (xyz, status).
    """
    if _compiled_grid(terrain):
        from .march_grid import view_points

        return view_points(terrain, rot, origin, intrinsics, width, height, max_range)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d = pixel_rays(u, v, *intrinsics) @ np.asarray(rot, np.float64).T
    o = np.broadcast_to(np.asarray(origin, np.float64), d.shape)
    hits = cast_rays(o.reshape(-1, 3), d.reshape(-1, 3), terrain, max_range, bisections, tol)
    return np.concatenate([hits.xy, hits.z[:, None]], 1), hits.status


def surface_facing(terrain: Terrain, x: np.ndarray, y: np.ndarray, s: np.ndarray) -> np.ndarray:
    """n . s at points (x, y): the cosine between the terrain's unit normal, from central differences half a
    sample apart, and the unit vector ``s``.

    Args:
        terrain: the surface.
        x, y: (M,) points.
        s: (3,) a unit vector.

    Returns:
        (M,); the normal is straight up where a difference reaches off the terrain (NaN).
    """
    e = 0.5 * (terrain.res if np.isfinite(terrain.res) else 1.0)
    if _compiled_grid(terrain):
        from .march_grid import facing

        return facing(terrain, x, y, s, e)
    gx = np.nan_to_num((terrain.height(x + e, y) - terrain.height(x - e, y)) / (2 * e))
    gy = np.nan_to_num((terrain.height(x, y + e) - terrain.height(x, y - e)) / (2 * e))
    return (s[2] - gx * s[0] - gy * s[1]) / np.sqrt(1.0 + gx * gx + gy * gy)  # n = (-gx, -gy, 1) / |.|


def _compiled_grid(terrain: Terrain) -> bool:
    """Whether geo/march_grid.py's compiled march serves: a DEM grid in the dataset's CRS, 2 x 2 cells or more."""
    return isinstance(terrain, GridTerrain) and terrain.to_grid is None and min(terrain.z.shape) >= 2


def _march(o, d, t, c, t_max, hxy, terrain: Terrain, tol: float, bisections: int):
    """March rays from their start (distance t, clearance c) to the ground.

    Returns:
        (t_hit, status): each ray's distance to its ground point, and how its march ended (HIT, LOST, FAR,
        GRAZING).
    """
    m = len(o)
    t, c = t.copy(), c.copy()
    status = np.full(m, GRAZING, np.int8)
    active = np.ones(m, bool)
    lo, hi = np.zeros(m), np.zeros(m)
    side = terrain.res / 2 if np.isfinite(terrain.res) else np.inf
    slope = terrain.max_slope()
    for _ in range(MAX_STEPS):
        idx = np.flatnonzero(active)
        if not len(idx):
            break
        if slope is not None:
            # sphere tracing: with slopes bounded by `slope` the ground is at least this far along the ray
            step = _sphere_step(o[idx], d[idx], t[idx], c[idx], hxy[idx], terrain, slope)
        else:  # safe for slopes up to 1 (45 degrees); at most half a cell sideways; never a vanishing step
            step = np.minimum(_ahead(c[idx], -d[idx, 2] + hxy[idx]), side / np.maximum(hxy[idx], 1e-12))
            step = np.maximum(step, 1e-3)
        t_new = np.minimum(t[idx] + step, t_max[idx])
        c_new = clearance_at(o[idx], d[idx], t_new, terrain)
        lost = np.isnan(c_new)
        status[idx[lost]] = LOST
        down = ~lost & (c_new <= (tol if slope is not None else 0.0))
        # a bracket to bisect; a ray that came down to within tol from above has met the ground where it is
        lo[idx[down]] = np.where(c_new[down] > 0, t_new[down], t[idx[down]])
        hi[idx[down]], status[idx[down]] = t_new[down], HIT
        far = ~lost & ~down & (t_new >= t_max[idx])
        status[idx[far]] = FAR
        t[idx], c[idx] = t_new, c_new
        active[idx[lost | down | far]] = False
    br = np.flatnonzero((status == HIT) & (lo < hi))  # the rays that stepped below the ground: bisect their bracket
    hi[br] = _bisect(o[br], d[br], lo[br], hi[br], terrain, bisections)
    return hi, status


def _sphere_step(o, d, t, c, hxy, terrain: Terrain, slope: float) -> np.ndarray:
    """How far each ray may go from o + t d, clearance ``c``, without passing below the ground: c over (descent +
    slope x sideways speed), with the terrain's slope near the ray where it has one (and a step that stays
    within its reach sideways), else its steepest anywhere."""
    near = getattr(terrain, "slope_near", lambda x, y: None)
    p = o + t[:, None] * d
    local = near(p[:, 0], p[:, 1])
    if local is None:
        return _ahead(c, -d[:, 2] + slope * hxy)
    s, reach = local
    with np.errstate(divide="ignore"):
        return np.minimum(_ahead(c, -d[:, 2] + s * hxy), np.where(hxy > 0, reach / hxy, np.inf))


def _ahead(c, rate):
    """How far a ray of clearance c may go when its clearance shrinks at most ``rate`` per metre: unbounded where
    it cannot shrink (a ray rising faster than the ground can, toward the sun)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(rate > 0, c / rate, np.inf)


def shadowed(points: np.ndarray, towards: np.ndarray, terrain: Terrain, lift: float = 0.1,
             max_range: float = 5000.0) -> np.ndarray:
    """Whether the terrain stands between each point and a far light (the sun).

    Args:
        points: (M, 3) points on the terrain.
        towards: (3,) the direction to the light, upward.
        terrain: the surface.
        lift: metres above each point its ray starts (far above the march's tolerance, so no point shades
            itself; a slope facing away from the light is dark by its own shading).
        max_range: metres along the ray, on a terrain whose top is not known: past them it is lit.

    Returns:
        (M,) bool: True where the ray toward the light meets the ground before it rises above the terrain's top.
        A ray that leaves the terrain's coverage is lit (nothing known stands there).

    Raises:
        ValueError: a light at or below the horizon.
    """
    o = np.asarray(points, np.float64).reshape(-1, 3) + [0.0, 0.0, lift]
    s = np.asarray(towards, np.float64) / np.linalg.norm(towards)
    if s[2] <= 0:
        raise ValueError(f"the light must be above the horizon: {towards}")
    top = terrain.top()
    if _compiled_grid(terrain) and top is not None:
        from .march_grid import blocked

        return blocked(o, s, terrain, TOLERANCE) == HIT
    c = o[:, 2] - terrain.height(o[:, 0], o[:, 1])
    out = c <= TOLERANCE  # below the ground even with the lift: a pit the light does not reach
    idx = np.flatnonzero(c > TOLERANCE)  # NaN: off the terrain, lit
    # past the terrain's top the ray is above every point of it
    t_max = np.full(len(idx), max_range) if top is None else np.maximum((top - o[idx, 2]) / s[2], 0.0)
    d = np.broadcast_to(s, (len(idx), 3))
    status = _march(o[idx], d, np.zeros(len(idx)), c[idx], t_max, np.full(len(idx), np.hypot(s[0], s[1])), terrain,
                    TOLERANCE, 0)[1]
    out[idx] = status == HIT
    return out


def _start(o, d, t_max, terrain: Terrain, status) -> tuple[np.ndarray, np.ndarray]:
    """Where each ray's march starts and its clearance there: the camera, or where the ray comes down to the
    terrain's highest point (no ground above it). Rays from a camera off the terrain or below it, or that
    leave the terrain before the start, get their code in ``status``."""
    t = np.zeros(len(o))
    c = clearance_at(o, d, t, terrain)
    status[np.isnan(c) & (status == HIT)] = UNCOVERED
    status[(c <= 0) & (status == HIT)] = BELOW
    active = status == HIT
    top = terrain.top()
    if top is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            skip = np.where(active & (d[:, 2] < 0), (o[:, 2] - top) / -d[:, 2], 0.0)
        t = np.clip(skip, 0.0, t_max)
        c = np.where(t > 0, clearance_at(o, d, t, terrain), c)
        status[active & np.isnan(c)] = LOST
    return t, c


def _bisect(o, d, a, b, terrain: Terrain, n: int) -> np.ndarray:
    """The far end of each bracket [a, b] (clearance above at a, at or below at b) after ``n`` halvings."""
    for _ in range(n):
        mid = (a + b) / 2
        below = clearance_at(o, d, mid, terrain) <= 0
        b = np.where(below, mid, b)
        a = np.where(below, a, mid)
    return b


def clearance_at(o: np.ndarray, d: np.ndarray, t: np.ndarray, terrain: Terrain) -> np.ndarray:
    """Height above the terrain of points along rays.

    Args:
        o: (M, 3) ray origins.
        d: (M, 3) unit directions.
        t: (M,) distances along the rays.
        terrain: the surface.

    Returns:
        (M,) heights of o + t d above the terrain; NaN where the terrain is not known.
    """
    p = o + t[:, None] * d
    return p[:, 2] - terrain.height(p[:, 0], p[:, 1])


def camera_heights(x, y, alt, alt_ref, terrain: Terrain, takeoff_z=None) -> tuple[np.ndarray, np.ndarray]:
    """Each camera's height in the terrain's datum, from its altitude and altitude reference.

    Args:
        x, y: (N,) camera positions, metres.
        alt: (N,) altitudes as the poses give them.
        alt_ref: (N,) "agl", "asl" or "takeoff" per pose.
        terrain: the ground.
        takeoff_z: (N,) ground height of each pose's take-off point (NaN where unknown), for "takeoff".

    Returns:
        (z, why): camera heights, and per pose None or why its height cannot be known.
    """
    alt = np.asarray(alt, np.float64)
    ref = np.asarray(alt_ref, dtype=object)
    ground = terrain.height(x, y)
    takeoff_z = np.full(len(alt), np.nan) if takeoff_z is None else np.asarray(takeoff_z, np.float64)
    z = np.where(ref == "asl", alt, np.where(ref == "takeoff", takeoff_z + alt, ground + alt))
    why = np.full(len(alt), None, dtype=object)
    why[(ref == "takeoff") & np.isnan(takeoff_z)] = ("alt_ref takeoff needs the take-off point: a "
                                                     "takeoff_elevation column, or takeoff_x, takeoff_y on the DEM")
    why[np.isnan(ground) & (why == None)] = ("the DEM has no height at the camera's position (outside it, or NaN "  # noqa: E711
                                             "or nodata there)")
    return z, why


def takeoff_heights(takeoff: dict | None, rows: np.ndarray, terrain: Terrain, crs_wkt: str | None,
                    source: str) -> np.ndarray:
    """The ground height of each row's take-off point.

    Args:
        takeoff: the pose file's takeoff_* columns by suffix (elevation, x, y, lat, lon), or None.
        rows: the rows wanted.
        terrain: the ground.
        crs_wkt: the terrain's CRS (for takeoff_lat, takeoff_lon).
        source: the pose file, for errors.

    Returns:
        (len(rows),) takeoff_elevation, else the terrain at takeoff_x, y (or takeoff_lat, lon); NaN where the
        file says nothing of it.
    """
    t = takeoff or {}
    if "elevation" in t:
        return t["elevation"][rows]
    if {"x", "y"} <= set(t):
        return terrain.height(t["x"][rows], t["y"][rows])
    if {"lat", "lon"} <= set(t):
        x, y = lonlat_to_dataset(t["lon"][rows], t["lat"][rows], crs_wkt, source)
        return terrain.height(x, y)
    return np.full(len(rows), np.nan)
