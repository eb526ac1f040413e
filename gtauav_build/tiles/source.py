"""The satellite mosaic: a GeoTIFF or plain image read in windows with rasterio.

Geographic CRSs (degrees) are refused: tiles are cut on a metric grid, and a
silent reprojection would resample the imagery twice. The message names the
UTM zone to warp to. Rotated or sheared geotransforms are refused likewise.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import CRSError, InputError, UsageError
from ..log import get_logger
from ..tables.images import require_regular

# GDAL's block cache holds decoded strips shared by neighbouring windows; a
# fixed size keeps peak memory bounded whatever the mosaic's size.
GDAL_CACHE_MB = 64


@dataclass
class Mosaic:
    """An open mosaic: pixel grid, georeferencing and windowed reads.

    x0, y0: ground coordinates of the north-west corner of pixel (0, 0), metres.
    res_x, res_y: pixel size east and south, metres (both > 0).
    crs_wkt: the CRS as WKT, or None for a local metric frame (a game map).
    """

    path: Path
    width: int
    height: int
    x0: float
    y0: float
    res_x: float
    res_y: float
    crs_wkt: str | None
    color_bands: list[int]
    alpha_band: int | None
    nodata: float | None
    use_dataset_mask: bool
    _ds: object = field(default=None, repr=False)
    _env: object = field(default=None, repr=False)
    _base: object = field(default=None, repr=False)  # the file under a WarpedVRT

    @property
    def has_mask(self) -> bool:
        """True when the mosaic marks invalid pixels (an alpha band, nodata or a dataset mask)."""
        return self.alpha_band is not None or self.nodata is not None or self.use_dataset_mask

    @property
    def width_m(self) -> float:
        """Ground width of the mosaic, metres."""
        return self.width * self.res_x

    @property
    def height_m(self) -> float:
        """Ground height of the mosaic, metres."""
        return self.height * self.res_y

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(minx, miny, maxx, maxy) of the mosaic, metres."""
        return (self.x0, self.y0 - self.height_m, self.x0 + self.width_m, self.y0)

    def read(self, row0: int, row1: int, col0: int, col1: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Read a window, zero-padded outside the mosaic.

        Args:
            row0, row1: rows [row0, row1), may pass the mosaic's edges.
            col0, col1: columns [col0, col1).

        Returns:
            (rgb uint8 (h, w, 3), valid uint8 (h, w) with 1 = valid, or None when every pixel of the window lies on
            the mosaic and the mosaic has no mask).
        """
        from rasterio.windows import Window

        h, w = row1 - row0, col1 - col0
        r0, r1 = max(row0, 0), min(row1, self.height)
        c0, c1 = max(col0, 0), min(col1, self.width)
        inside = row0 >= 0 and col0 >= 0 and row1 <= self.height and col1 <= self.width
        rgb = np.zeros((h, w, 3), dtype=np.uint8)
        valid = None if (inside and not self.has_mask) else np.zeros((h, w), dtype=np.uint8)
        if r1 <= r0 or c1 <= c0:
            return rgb, valid
        win = Window(c0, r0, c1 - c0, r1 - r0)
        try:
            data = self._ds.read(self.color_bands, window=win)
        except Exception as exc:
            raise InputError(f"{self.path}: cannot read pixels {r0}:{r1}, {c0}:{c1} ({exc})") from exc
        sub = np.moveaxis(data, 0, -1)
        if sub.shape[-1] == 1:
            sub = np.repeat(sub, 3, axis=-1)
        rgb[r0 - row0 : r1 - row0, c0 - col0 : c1 - col0] = sub
        if valid is not None:
            valid[r0 - row0 : r1 - row0, c0 - col0 : c1 - col0] = self._valid(win, data)
        return rgb, valid

    def _valid(self, win, data: np.ndarray) -> np.ndarray:
        if self.alpha_band is not None:
            return (self._ds.read(self.alpha_band, window=win) > 0).astype(np.uint8)
        if self.nodata is not None:
            return (~np.all(data == self.nodata, axis=0)).astype(np.uint8)
        if self.use_dataset_mask:
            return (self._ds.read_masks(1, window=win) > 0).astype(np.uint8)
        return np.ones(data.shape[1:], dtype=np.uint8)

    def close(self) -> None:
        """Close the underlying raster."""
        if self._ds is not None:
            self._ds.close()
            self._ds = None
        if self._base is not None:
            self._base.close()
            self._base = None
        if self._env is not None:
            self._env.close()  # the ExitStack of the file and its GDAL environment
            self._env = None

    def __enter__(self) -> "Mosaic":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class MosaicSpec:
    """How to open a mosaic, as plain data a task can carry to another process or machine (an open rasterio
    dataset cannot be pickled); the same spec opens the same pixels wherever it is opened."""

    path: str
    bounds: tuple[float, float, float, float] | None = None
    crs: str | None = None
    warp: bool = False

    def open(self) -> Mosaic:
        """Open it (close the Mosaic when done)."""
        if self.warp:
            return open_warped_mosaic(Path(self.path), dst_crs=self.crs)
        return open_mosaic(Path(self.path), bounds=self.bounds, crs=self.crs)


def utm_epsg(west: float, south: float, east: float, north: float) -> int | None:
    """The WGS 84 UTM zone of a lon/lat box's centre.

    Args:
        west, south, east, north: the box, degrees.

    Returns:
        The zone's EPSG code (326xx north, 327xx south), or None outside UTM's latitudes.
    """
    lon, lat = (west + east) / 2, (south + north) / 2
    if not (-80 <= lat <= 84 and -180 <= lon <= 180):
        return None
    zone = min(int((lon + 180) // 6) + 1, 60)
    return (32600 if lat >= 0 else 32700) + zone


def _utm_hint(lonlat_bounds) -> str:
    """The gdalwarp target for a raster in degrees: the UTM zone of its (west, south, east, north) centre."""
    code = utm_epsg(*lonlat_bounds)
    return f"EPSG:{code}" if code else "a UTM zone (EPSG:326xx north, EPSG:327xx south)"


def parse_crs(text: str | None) -> str | None:
    """A user's CRS string (EPSG:32633, WKT, PROJ) as WKT, checked to be projected."""
    if text is None:
        return None
    from pyproj import CRS
    from pyproj.exceptions import CRSError as PyprojCRSError

    try:
        crs = CRS.from_user_input(text)
    except PyprojCRSError as exc:
        raise UsageError(f"--crs {text!r} is not a CRS pyproj understands ({exc}); try EPSG:32633") from exc
    if not crs.is_projected:
        raise UsageError(f"--crs {text!r} is not a projected CRS in metres; use e.g. a UTM zone (EPSG:326xx)")
    return crs.to_wkt()


def _gdal_threads() -> str:
    """GDAL's decoding threads: every core, unless the environment says otherwise (a cluster worker: 1)."""
    return os.environ.get("GDAL_NUM_THREADS", "ALL_CPUS")


def _open_file(path: Path):
    """(rasterio dataset, the ExitStack that holds it and this module's GDAL environment: close it to close both)."""
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioIOError

    if not path.exists():
        raise InputError(f"{path}: mosaic not found")
    require_regular(path, "mosaic")  # a FIFO would block GDAL forever
    stack = contextlib.ExitStack()  # the GDAL environment stays entered while the mosaic is open
    stack.enter_context(rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB, GDAL_PAM_ENABLED="NO", GDAL_NUM_THREADS=_gdal_threads()))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            return stack.enter_context(rasterio.open(path)), stack
    except RasterioIOError as exc:
        stack.close()
        raise InputError(f"{path}: not a readable image or GeoTIFF ({exc})") from exc


def open_mosaic(
    path: Path,
    bounds: tuple[float, float, float, float] | None = None,
    crs: str | None = None,
) -> Mosaic:
    """Open a mosaic for windowed reading; refuse what cannot be tiled on a metric grid.

    Args:
        path: a GeoTIFF (north-up, 8-bit), or a plain image.
        bounds: (minx, miny, maxx, maxy) metres georeferencing a plain image; for a GeoTIFF they override the
            file's own, with a warning.
        crs: the CRS of the bounds; for a GeoTIFF it must agree with the file's.

    Returns:
        The Mosaic (a context manager that closes the file).

    Raises:
        InputError, CRSError, UsageError: one line naming the file or option and what to do.
    """
    from rasterio.enums import ColorInterp

    path = Path(path)
    ds, env = _open_file(path)
    try:
        mosaic = _describe(ds, path, bounds, crs, ColorInterp)
    except BaseException:
        env.close()
        raise
    mosaic._ds = ds
    mosaic._env = env
    return mosaic


def open_warped_mosaic(
    path: Path,
    lonlat_bounds: tuple[float, float, float, float] | None = None,
    dst_crs: str | None = None,
    mismatch_px: float = 2.0,
) -> Mosaic:
    """Open a mosaic in degrees (or without georeferencing) through a WarpedVRT onto a metric CRS.

    Real datasets (UAV-VisLoc) ship maps in WGS84 lon/lat, sometimes with the
    corners only in a side file. The warp (bilinear) happens window by window as
    the tiler reads, so nothing is written and memory stays bounded. A file
    already in a projected CRS opens unwarped.

    Args:
        path: the mosaic.
        lonlat_bounds: (west, south, east, north) outer pixel edges, degrees: georeference a file that has none,
            and are checked against one that has.
        dst_crs: the metric CRS to warp to (default: the UTM zone of the map's centre).
        mismatch_px: how far (pixels) the file's own corners may lie from ``lonlat_bounds`` before a warning.

    Returns:
        The Mosaic.
    """
    from pyproj import CRS
    from rasterio.enums import ColorInterp, Resampling
    from rasterio.transform import array_bounds, from_bounds
    from rasterio.vrt import WarpedVRT
    from rasterio.warp import calculate_default_transform

    path = Path(path)
    ds, env = _open_file(path)
    file_crs = CRS.from_wkt(ds.crs.to_wkt()) if ds.crs is not None else None
    if file_crs is not None and file_crs.is_projected:  # nothing to warp; --crs must agree with the file's
        env.close()
        return open_mosaic(path, crs=dst_crs)
    try:
        src_crs, src_transform = _warp_source(ds, path, file_crs, lonlat_bounds, mismatch_px, from_bounds)
        w, s, e, n = array_bounds(ds.height, ds.width, src_transform)
        refuse_impossible_degrees(path, file_crs.name if file_crs is not None else "WGS 84", (w, s, e, n))
        if e - w > MAX_WARP_DEGREES or n - s > MAX_WARP_DEGREES:
            raise CRSError(f"{path}: spans {e - w:.1f} x {n - s:.1f} degrees (lon {w:.1f}..{e:.1f}, lat {s:.1f}..{n:.1f}); "
                           f"one projected grid in metres cannot hold more than about {MAX_WARP_DEGREES} degrees "
                           "without distorting it; cut out the area first (gdal_translate -projwin W N E S in.tif "
                           "part.tif)")
        if dst_crs is None:
            code = utm_epsg(w, s, e, n)
            if code is None:
                raise CRSError(f"{path}: lies outside the UTM zones (lat {s:.2f}..{n:.2f}); give a projected CRS")
            dst_crs = f"EPSG:{code}"
        dst = CRS.from_wkt(parse_crs(dst_crs))  # a projected CRS, or a clear error
        has_alpha = bool(alpha_bands(list(ds.colorinterp), ColorInterp))
        # the output grid is computed here: GDAL's own guess ignores an overriding src_transform
        dst_transform, dst_w, dst_h = calculate_default_transform(src_crs, dst.to_wkt(), ds.width, ds.height,
                                                                  w, s, e, n)
        vrt = WarpedVRT(
            ds, crs=dst.to_wkt(), src_crs=src_crs, src_transform=src_transform,
            transform=dst_transform, width=dst_w, height=dst_h,
            resampling=Resampling.bilinear, add_alpha=not has_alpha and ds.nodata is None,
        )
        mosaic = _describe(vrt, path, None, None, ColorInterp)
    except BaseException:
        env.close()
        raise
    mosaic._ds, mosaic._base, mosaic._env = _RowCache(vrt), ds, env
    return mosaic


class _RowCache:
    """Reads of a WarpedVRT, by whole rows of its blocks, each warped once.

    GDAL warps a VRT block by block (128 rows x 512 columns) and warps again
    whatever its cache has let go; the tiler's windows overlap and are not
    block-aligned, which made every block warp about twice. Here each band of
    a block row is warped in one full-width read, kept while the tiler's
    windows still need it (they move down the map), and dropped after.
    """

    def __init__(self, vrt, keep_rows: int = 4):
        self.vrt = vrt
        self.rows = vrt.block_shapes[0][0]
        self.keep = keep_rows
        self.cache: dict[int, np.ndarray] = {}

    def _block_row(self, i: int) -> np.ndarray:
        from rasterio.windows import Window

        if i not in self.cache:
            r0 = i * self.rows
            h = min(self.rows, self.vrt.height - r0)
            block = self.vrt.read(window=Window(0, r0, self.vrt.width, h))
            while len(self.cache) >= self.keep:  # the least recently warped goes first
                del self.cache[next(iter(self.cache))]
            self.cache[i] = block
        return self.cache[i]

    def read(self, indexes, window):
        r0, c0 = int(window.row_off), int(window.col_off)
        r1, c1 = r0 + int(window.height), c0 + int(window.width)
        first, last = r0 // self.rows, (r1 - 1) // self.rows
        self.keep = max(self.keep, last - first + 2)
        rows = np.concatenate([self._block_row(i)[:, :, c0:c1] for i in range(first, last + 1)], axis=1)
        sub = rows[:, r0 - first * self.rows : r1 - first * self.rows]
        idx = [i - 1 for i in ([indexes] if isinstance(indexes, int) else indexes)]
        out = sub[idx]
        return out[0] if isinstance(indexes, int) else out

    def close(self) -> None:
        self.cache.clear()
        self.vrt.close()


MAX_WARP_DEGREES = 20.0


def _check_orientation(path: Path, t) -> None:
    """Refuse a rotated, sheared or mirrored geotransform in one line (rows must run south, columns east)."""
    if t.b != 0 or t.d != 0:
        raise InputError(f"{path}: the geotransform is rotated or sheared ({tuple(t)[:6]}); "
                         f"warp it north-up first (gdalwarp {path} northup.tif)")
    if t.e >= 0 or t.a <= 0:
        which = "south-up (pixel height %g >= 0)" % t.e if t.e >= 0 else "mirrored east-west (pixel width %g <= 0)" % t.a
        raise InputError(f"{path}: the image is stored {which}; warp it north-up first "
                         f"(gdalwarp {path} northup.tif)")


def _gcp_hint(ds, path: Path) -> str:
    """Text for a raster georeferenced by ground control points only ('' when it has none)."""
    try:
        points, crs = ds.gcps
    except Exception:  # a VRT or a driver without GCP support
        return ""
    if not points:
        return ""
    source = crs.to_string() if crs is not None else "EPSG:4326"
    if crs is None or crs.is_geographic:  # the UTM zone of the points, as for other rasters in degrees
        xs, ys = [p.x for p in points], [p.y for p in points]
        target = _utm_hint((min(xs), min(ys), max(xs), max(ys)))
    else:
        target = source
    return (f"; it has {len(points)} ground control points ({source}): warp with them first, "
            f"e.g. gdalwarp -r bilinear -tps -t_srs {target} {path} warped.tif")


def _warp_source(ds, path, file_crs, lonlat_bounds, mismatch_px, from_bounds):
    """(source CRS, source transform) from the file, the side-file corners, or both (checked)."""
    t = ds.transform
    if not t.is_identity:
        _check_orientation(path, t)
    side = None
    if lonlat_bounds is not None:
        west, south, east, north = map(float, lonlat_bounds)
        if not (east > west and north > south):
            raise InputError(f"{path}: corner coordinates west {west}, south {south}, east {east}, north {north} "
                             "do not span a box (need west < east, south < north)")
        side = from_bounds(west, south, east, north, ds.width, ds.height)
    if file_crs is None or t.is_identity:
        if side is None:
            raise InputError(f"{path}: has no georeferencing and no corner coordinates were given{_gcp_hint(ds, path)}")
        return "EPSG:4326", side
    _check_orientation(path, t)
    if side is not None:
        # both given: the file wins, but a disagreement beyond a couple of pixels is worth a word
        dx = max(abs(t.c - side.c), abs((t.c + t.a * ds.width) - (side.c + side.a * ds.width))) / abs(t.a)
        dy = max(abs(t.f - side.f), abs((t.f + t.e * ds.height) - (side.f + side.e * ds.height))) / abs(t.e)
        if max(dx, dy) > mismatch_px:
            get_logger("tile").warning(
                f"{path}: its own georeferencing and the given corner coordinates differ by "
                f"{max(dx, dy):.1f} pixels; using the file's"
            )
    return file_crs.to_wkt(), t


def alpha_bands(interp: list, ColorInterp) -> list[int]:
    """The 1-based bands that mark valid pixels: those the file marks as alpha, else band 2 of a two-band
    (grey + alpha) file. An unmarked fourth band is not alpha (it may be near infrared)."""
    alpha = [i + 1 for i, c in enumerate(interp) if c == ColorInterp.alpha]
    return alpha or ([2] if len(interp) == 2 else [])


def _bands(ds, path: Path, ColorInterp) -> tuple[list[int], list[int]]:
    """The alpha band(s) and the colour bands (RGB, or one grey band) of a mosaic."""
    interp = list(ds.colorinterp)
    alpha = alpha_bands(interp, ColorInterp)
    others = [i + 1 for i in range(len(interp)) if i + 1 not in alpha]
    color = others[:3] if len(others) >= 3 else others[:1]
    dropped = [b for b in others if b not in color]
    if dropped:  # e.g. RGB + near infrared: band 4 is not an alpha band unless the file says so
        get_logger("tile").warning(
            f"{path}: using bands {color} as RGB; dropped band(s) {dropped} "
            f"({', '.join(interp[b - 1].name for b in dropped)}), which the file does not mark as alpha")
    if not color:
        raise InputError(f"{path}: no colour band found (bands: {[c.name for c in interp]})")
    return alpha, color


def _placement(ds, path: Path, bounds) -> tuple[float, float, float, float]:
    """The mosaic's north-west corner and pixel size (x0, y0, res_x, res_y): from --bounds, else the file's
    north-up transform."""
    t = ds.transform
    if not t.is_identity:
        _check_orientation(path, t)
    if bounds is not None:
        minx, miny, maxx, maxy = bounds
        if not all(np.isfinite(bounds)):
            raise UsageError(f"--bounds {bounds}: every value must be a finite number of metres")
        if not (maxx > minx and maxy > miny):
            raise UsageError(f"--bounds {bounds}: need MINX < MAXX and MINY < MAXY")
        if not t.is_identity:
            get_logger("tile").warning(f"{path}: --bounds overrides the file's own georeferencing")
        return minx, maxy, (maxx - minx) / ds.width, (maxy - miny) / ds.height
    if t.is_identity:
        gcps = _gcp_hint(ds, path)
        raise InputError(f"{path}: has no georeferencing{gcps}" if gcps else
                         f"{path}: has no georeferencing; give --bounds MINX MINY MAXX MAXY "
                         "(metres; add --crs EPSG:xxxx, or leave it out for a local frame)")
    return t.c, t.f, t.a, -t.e


def refuse_impossible_degrees(path: Path, crs_name: str, extent: tuple) -> None:
    """Refuse a file tagged geographic whose bounds cannot be degrees: its CRS tag is wrong (most often metres
    tagged WGS 84), and a warp of those numbers would be nonsense.

    Args:
        path: the raster, for the message.
        crs_name: its tagged CRS's name.
        extent: (west, south, east, north) in the tagged units.

    Raises:
        CRSError: saying the tag is wrong and how to set the right one.
    """
    west, south, east, north = (float(v) for v in extent)
    if max(abs(south), abs(north)) <= 90 and max(abs(west), abs(east)) <= 360:
        return
    raise CRSError(f"{path}: tagged with a geographic CRS ({crs_name}, degrees), but its bounds [{west:.6g}, "
                   f"{south:.6g}, {east:.6g}, {north:.6g}] cannot be degrees (latitudes past 90): the CRS tag is wrong "
                   "(these look like metres). Set the CRS it was made in, e.g. `gdal_edit.py -a_srs EPSG:32633 "
                   f"{path}` or `rio edit-info --crs EPSG:32633 {path}` with its real EPSG code")


def _file_crs(ds, path: Path, user_crs: str | None, extent: tuple) -> str:
    """The file's own CRS as WKT: metric, and the one --crs names when given."""
    from pyproj import CRS

    file_crs = CRS.from_wkt(ds.crs.to_wkt())
    if file_crs.is_geographic:
        refuse_impossible_degrees(path, file_crs.name, extent)
        raise CRSError(
            f"{path}: the CRS is geographic ({file_crs.name}, degrees); tiles need metres. "
            f"Give --warp to warp it while tiling, or warp it first: "
            f"gdalwarp -t_srs {_utm_hint(extent)} -r bilinear {path} projected.tif"
        )
    if user_crs is not None and not CRS.from_wkt(user_crs).equals(file_crs, ignore_axis_order=True):
        raise CRSError(
            f"{path}: its CRS ({file_crs.name}) does not match --crs ({CRS.from_wkt(user_crs).name}); "
            "drop --crs or warp the file to that CRS"
        )
    return file_crs.to_wkt()


def _describe(ds, path: Path, bounds, crs_text, ColorInterp) -> Mosaic:
    if ds.dtypes[0] != "uint8":
        raise InputError(
            f"{path}: pixel type {ds.dtypes[0]} is not supported; convert to 8-bit first "
            f"(gdal_translate -ot Byte -scale {path} out.tif)"
        )
    alpha, color = _bands(ds, path, ColorInterp)
    user_crs = parse_crs(crs_text)
    x0, y0, res_x, res_y = _placement(ds, path, bounds)
    crs_wkt = user_crs
    if ds.crs is not None and bounds is None:
        crs_wkt = _file_crs(ds, path, user_crs, (x0, y0 - ds.height * res_y, x0 + ds.width * res_x, y0))
    nodata = ds.nodata if not alpha else None
    mask_flags = ds.mask_flag_enums[0] if ds.count else []
    from rasterio.enums import MaskFlags

    per_dataset = MaskFlags.per_dataset in mask_flags and not alpha and nodata is None
    return Mosaic(
        path=path,
        width=ds.width,
        height=ds.height,
        x0=float(x0),
        y0=float(y0),
        res_x=float(res_x),
        res_y=float(res_y),
        crs_wkt=crs_wkt,
        color_bands=color,
        alpha_band=alpha[0] if alpha else None,
        nodata=nodata,
        use_dataset_mask=per_dataset,
    )


