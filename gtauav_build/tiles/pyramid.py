"""Cut a mosaic into a zoom-level tile pyramid, in bounded memory, resumably.

The levels stream band by band (tiles/level_stream.py): each chain of levels reads
the source once, in full-width bands, and every level keeps only a rolling
buffer of rows, cutting a row of tiles for every offset as soon as it holds
one; memory is a few bands per level whatever the mosaic's size. Encoding
and writing run in a thread pool (OpenCV releases the GIL); each tile is
written to a temporary name and renamed, so a tile under its final name is
always complete.

Resume: dataset.json's "tiles" section records the arguments and a status.
- same arguments, status "complete", tiles.parquet present: nothing to do;
- same arguments, interrupted: recompute the grid, skip tiles whose file
  exists (complete by the rename rule), write the rest and the table;
- other arguments: refused unless overwrite=True, which deletes satellite/
  and tiles.parquet first.
"""

from __future__ import annotations

import math
import shutil
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import shapely
from tqdm import tqdm

from ..cluster.executor import SERIAL, Executor, runs_here
from ..cores import default_workers
from ..errors import DatasetError, UsageError
from ..log import get_logger, progress_enabled
from ..tables.atomic import remove_stale_temporaries
from ..tables.format import TABLES, write_dataset_table
from ..tables.images import check_declared_raster
from ..tables.lock import locked
from ..tables.manifest import begin_section, commit_section, file_fingerprint, mark_stale, read_manifest
from .encode import FORMATS, SATELLITE_DIR, TileEncoder
from .grid import TileGrid, tile_name
from .level_stream import stream_levels
from .source import Mosaic, MosaicSpec
from .stripes import WORK_DIR, cut_in_stripes, remove_work

log = get_logger("tile")

TILES_TABLE = TABLES["tiles"].file


@dataclass
class TileOptions:
    """`gtauav tile`'s settings: levels, tile size, grid offsets, format, valid-pixel floor, threads."""
    zooms: list[int]
    tile_size: int = 256
    offsets: list[int] = field(default_factory=lambda: [0])
    fmt: str = "png"
    min_valid: float = 0.0
    workers: int = field(default_factory=default_workers)  # threads encoding tiles
    png_compression: int = 1
    jpeg_quality: int = 92
    force: bool = False  # cut levels far past the mosaic's resolution, or a huge number of tiles

    def validate(self) -> None:
        """Refuse option values the tiler cannot use, with the flag named."""
        if not self.zooms:
            raise UsageError("--zooms selects no level; give e.g. --zooms 4-7 or --zooms 2,3")
        if any(z < 0 or z > 24 for z in self.zooms):
            raise UsageError(f"--zooms {self.zooms}: levels must lie in 0..24")
        if self.tile_size < 16 or self.tile_size > 4096:
            raise UsageError(f"--tile-size {self.tile_size}: must lie in 16..4096")
        bad = [o for o in self.offsets if not 0 <= o < self.tile_size]
        if bad:
            raise UsageError(f"--offset {bad[0]}: must lie in 0..{self.tile_size - 1} (pixels at each level)")
        if self.fmt not in FORMATS:
            raise UsageError(f"--format {self.fmt!r}: choose one of {', '.join(FORMATS)}")
        if not 0.0 <= self.min_valid <= 1.0:
            raise UsageError(f"--min-valid {self.min_valid}: must lie in 0..1")
        if self.workers < 1:
            raise UsageError(f"--workers {self.workers}: must be at least 1")

    def encoder(self) -> TileEncoder:
        """The encoding settings, as workers are sent them."""
        return TileEncoder(self.fmt, self.png_compression, self.jpeg_quality, self.min_valid)

    def record(self) -> dict:
        """The arguments that decide the output (workers do not)."""
        return {
            "zooms": sorted(set(self.zooms)),
            "tile_size": self.tile_size,
            "offsets": sorted(set(self.offsets)),
            "format": self.fmt,
            "min_valid": self.min_valid,
        }


@dataclass
class TileSummary:
    """What a tiling run did: tiles per level, written, reused, skipped."""
    tiles_per_zoom: dict[int, int]
    written: int
    reused: int
    skipped_empty: int
    skipped_low_valid: int
    seconds: float
    up_to_date: bool = False
    dataset: Path | None = None
    # (cut, kept from an earlier run, begun again: a worker lost or a run stopped) when cut in stripes
    stripes: tuple[int, int, int] | None = None
    stripe_work: dict | None = None  # the stripes' summed tiles, bands read and owned, bytes written, seconds

    @property
    def total(self) -> int:
        """Tiles in the pyramid."""
        return sum(self.tiles_per_zoom.values())

    def lines(self) -> list[str]:
        """The summary gtauav tile logs."""
        if self.up_to_date:
            return [f"{self.dataset}: tiles are up to date ({self.total} tiles); nothing to do"]
        per = ", ".join(f"z{z}: {c}" for z, c in self.tiles_per_zoom.items())
        return [f"{self.total} tiles ({per}); wrote {self.written}, kept {self.reused} from an earlier run, "
                f"skipped {self.skipped_empty} empty and {self.skipped_low_valid} below --min-valid; "
                + (f"{self.stripes[0]} stripes cut ({self.stripes[2]} begun again), {self.stripes[1]} kept "
                   "from an earlier run; " if self.stripes else "")
                + f"{self.seconds:.1f} s"]


MAX_LEVELS_PAST_NATIVE = 4  # 16x upsampling: beyond that a level shows nothing the mosaic has
MAX_TILES = 2_000_000
def check_declared_size(mosaic: Mosaic) -> None:
    """Refuse a mosaic file whose header declares far more pixels than its bytes can hold (tables/images.py):
    tiling it would read terabytes of nothing."""
    check_declared_raster(mosaic.path, mosaic.width, mosaic.height, len(mosaic.color_bands), 1, "mosaic",
                          "crop it with --bounds, or pass --force to tile it anyway")


def check_levels(mosaic: Mosaic, grid: TileGrid, options: TileOptions) -> None:
    """Refuse levels far past the mosaic's own resolution, or more tiles than a disk holds.

    Args:
        mosaic: the source.
        grid: the tile grid.
        options: the tiling options (``force`` lets both through).

    Raises:
        UsageError: naming the levels and the tile count, and --force.
    """
    if options.force:
        return
    check_declared_size(mosaic)
    long_px = max(mosaic.width, mosaic.height)
    native = math.log2(long_px / options.tile_size)  # the level whose pixels are the mosaic's
    deepest = max(0, math.floor(native + 1e-9) + MAX_LEVELS_PAST_NATIVE)
    zooms = sorted(set(options.zooms))
    total = sum(math.prod(grid.tile_counts(z, o)) for z in zooms for o in set(options.offsets))
    too_deep = [z for z in zooms if z > deepest]
    if not too_deep and total <= MAX_TILES:
        return
    why = (f"level {too_deep[-1]} is {2 ** (too_deep[-1] - native):,.0f}x the resolution of the {long_px} px mosaic "
           f"(more than {MAX_LEVELS_PAST_NATIVE} levels past its own, level {native:.1f})" if too_deep else
           f"{total:,} tiles (more than {MAX_TILES:,})")
    fits = [z for z in range(deepest + 1)
            if sum(math.prod(grid.tile_counts(k, o)) for k in range(z + 1) for o in set(options.offsets)) <= MAX_TILES]
    raise UsageError(f"--zooms {','.join(map(str, zooms))}: {why}; sensible for this mosaic: 0-{fits[-1] if fits else 0} "
                     "(--zooms auto --poses P picks the levels your poses' footprints need); pass --force to cut "
                     "them anyway")


def grid_for(mosaic: Mosaic, tile_size: int) -> TileGrid:
    """The pyramid's grid: the mosaic's north-west corner and extent, tiles of ``tile_size`` pixels."""
    return TileGrid(mosaic.x0, mosaic.y0, mosaic.width_m, mosaic.height_m, tile_size)


def _mosaic_record(mosaic: Mosaic) -> dict:
    return {
        "path": str(mosaic.path),
        "width": mosaic.width,
        "height": mosaic.height,
        "bounds": list(mosaic.bounds),
        "res": [mosaic.res_x, mosaic.res_y],
    }


def _same_content(old: dict | None, now: dict) -> bool:
    """A mosaic is the same file when its size and sampled blocks are (its mtime may change with a copy)."""
    if not old:  # tiled before fingerprints were recorded
        return True
    return old.get("size") == now["size"] and old.get("sampled_sha256") == now["sampled_sha256"]


def _prepare(dataset: Path, mosaic: Mosaic, options: TileOptions, overwrite: bool) -> bool:
    """Check the dataset against these arguments; return True when it is already complete."""
    manifest = read_manifest(dataset)
    section = manifest.get("tiles")
    wanted = {"mosaic": _mosaic_record(mosaic), "arguments": options.record(), "crs_wkt": mosaic.crs_wkt}
    fingerprint = file_fingerprint(mosaic.path)
    sat = dataset / SATELLITE_DIR
    table = dataset / TILES_TABLE
    existing = section is not None or table.exists() or (sat.is_dir() and any(sat.iterdir()))
    if existing and not overwrite:
        if section is None:
            raise DatasetError(
                f"{dataset}: has satellite tiles or tiles.parquet but no record of how they were made; "
                "use --overwrite to rebuild, or another dataset directory"
            )
        same = all(section.get(k) == v for k, v in wanted.items())
        if same and not _same_content(section.get("mosaic_fingerprint"), fingerprint):
            raise DatasetError(
                f"{dataset}: {mosaic.path} has changed since it was tiled (its size or content differs); "
                "pass --overwrite to tile it anew"
            )
        if not same:
            diff = [k for k, v in wanted["arguments"].items() if section.get("arguments", {}).get(k) != v]
            what = ", ".join(diff) if diff else "the mosaic or CRS"
            raise DatasetError(
                f"{dataset}: was tiled with other arguments ({what} differ); "
                "pass --overwrite to replace its tiles, or choose another dataset directory"
            )
        if section.get("status") == "complete" and table.exists():
            return True
    if overwrite and existing:
        log.info(f"--overwrite: removing {sat} and {table}")
        shutil.rmtree(sat, ignore_errors=True)
        shutil.rmtree(dataset / WORK_DIR, ignore_errors=True)
        table.unlink(missing_ok=True)
        if manifest.get("pairing"):  # its pairs name the old tiles: readers must refuse them from now on
            mark_stale(dataset, "pairing", "the tiles were rebuilt with --overwrite")
            log.warning(f"{dataset}: its pairs were built on the old tiles and are now stale: rerun `gtauav pair`")
    sat.mkdir(parents=True, exist_ok=True)
    removed = remove_stale_temporaries(sat)
    if removed:
        log.info(f"removed {removed} partial tile file(s) left by an interrupted run")
    # a new version on every (re)build, kept by a resumed one: pairs record the version they were built on
    version = section.get("version") if section and not overwrite else None
    begin_section(dataset, "tiles", {**wanted, "mosaic_fingerprint": fingerprint, "version": version},
                  crs_wkt=mosaic.crs_wkt)
    return False


def _cut_levels(mosaic: Mosaic, grid: TileGrid, options: TileOptions, sat: Path) -> tuple[list, dict, Counter]:
    """Stream every level and offset of the mosaic, encoding each tile with enough valid pixels into ``sat``
    (``options.workers`` threads; a tile already there is kept). Returns the table rows (zoom, offset, x, y,
    path, valid fraction), tiles per level, and the counts written / reused / empty / low (below --min-valid)."""
    ext = FORMATS[options.fmt]
    existing = {p.name for p in sat.iterdir()}
    rows: list[tuple] = []
    counts = {z: 0 for z in sorted(set(options.zooms))}
    tally: Counter = Counter(written=0, reused=0, empty=0, low=0)
    jobs = [(z, o) for z in sorted(set(options.zooms)) for o in sorted(set(options.offsets))]
    total_tiles = sum(math.prod(grid.tile_counts(z, o)) for z, o in jobs)
    bar = tqdm(total=total_tiles, unit="tile", desc="tiling", disable=not progress_enabled(), leave=False)
    encode = options.encoder()
    pending = threading.BoundedSemaphore(32 * options.workers)  # tiles queued for encoding, bounded in memory
    errors: list[BaseException] = []

    def done(fut):
        pending.release()
        if fut.exception() is not None:
            errors.append(fut.exception())

    def on_tile(zoom, offset, x, y, rgb, alpha):
        if errors:
            raise errors[0]
        bar.update(1)
        frac = 1.0 if alpha is None else float(alpha.mean())
        if frac <= 0.0 or frac < options.min_valid:
            tally["empty" if frac <= 0.0 else "low"] += 1
            return
        name = tile_name(zoom, offset, x, y, ext.lstrip("."))
        rows.append((zoom, offset, x, y, f"{SATELLITE_DIR}/{name}", frac))
        counts[zoom] += 1
        if name in existing:
            tally["reused"] += 1
            return
        pending.acquire()
        pool.submit(encode, sat / name, rgb, alpha).add_done_callback(done)
        tally["written"] += 1

    with ThreadPoolExecutor(max_workers=options.workers) as pool:
        stream_levels(mosaic, grid, sorted(set(options.zooms)), sorted(set(options.offsets)), on_tile)
    bar.close()
    if errors:
        raise errors[0]
    return rows, counts, tally


@locked("dataset")
def build_pyramid(
    mosaic: Mosaic,
    dataset: Path,
    options: TileOptions,
    overwrite: bool = False,
    command_args: dict | None = None,
    executor: Executor = SERIAL,
    spec: MosaicSpec | None = None,
) -> TileSummary:
    """Tile ``mosaic`` into ``dataset`` (resume rules in the module doc).

    Args:
        mosaic: an open Mosaic.
        dataset: the dataset directory; its writer lock is held throughout.
        options: levels, tile size, offsets, format, workers.
        overwrite: replace tiles made with other arguments (and mark the pairing stale).
        command_args: the command line's arguments, recorded in dataset.json.
        executor: SERIAL streams the levels here (on ``options.workers`` encoding threads); any other
            cluster/executor.py Executor cuts them in stripes there (tiles/stripes.py), the same tiles.
        spec: how the executor's workers open ``mosaic`` (needed with an executor other than SERIAL).

    Returns:
        The run's TileSummary.

    Raises:
        UsageError, DatasetError: one line naming the option or what is in the way.
    """
    options.validate()
    here = runs_here(executor, "tile")
    dataset = Path(dataset)
    t_start = time.perf_counter()
    grid = grid_for(mosaic, options.tile_size)
    check_levels(mosaic, grid, options)
    dataset.mkdir(parents=True, exist_ok=True)
    if _prepare(dataset, mosaic, options, overwrite):
        section = read_manifest(dataset)["tiles"]
        counts = {int(k): v for k, v in section.get("tiles_per_zoom", {}).items()}
        return TileSummary(counts, 0, sum(counts.values()), 0, 0, time.perf_counter() - t_start, up_to_date=True,
                           dataset=dataset)

    if here:
        rows, counts, tally = _cut_levels(mosaic, grid, options, dataset / SATELLITE_DIR)
    else:
        rows, counts, tally = cut_in_stripes(executor, spec, mosaic, grid, options.zooms, options.offsets,
                                             options.encoder(), dataset)
    if not rows:
        raise DatasetError(
            f"{mosaic.path}: no tile at zooms {options.zooms} has valid pixels"
            + (f" above --min-valid {options.min_valid}" if options.min_valid > 0 else "")
            + "; check the mosaic's alpha band or nodata value"
        )
    write_tiles_table(dataset, grid, rows, mosaic.crs_wkt)
    seconds = time.perf_counter() - t_start
    commit_section(dataset, "tiles", {
        "grid": grid.to_dict() | {"level0_extent": grid.extent, "gsd": {str(z): grid.gsd(z) for z in counts}},
        "tiles_per_zoom": {str(z): c for z, c in counts.items()},
        "tile_count": len(rows),
        "command": command_args or {},
    })
    remove_work(dataset)  # the markers fed the table: a rerun now finds the section complete
    return TileSummary(counts, tally["written"], tally["reused"], tally["empty"], tally["low"], seconds, dataset=dataset,
                       stripes=None if here else (tally["stripes_run"], tally["stripes_kept"], tally["stripes_rerun"]),
                       stripe_work=tally.get("work"))


def tile_mosaic(dataset: Path, mosaic: Path, options: TileOptions, bounds: tuple | None = None,
                crs: str | None = None, warp: bool = False, overwrite: bool = False,
                choose_zooms: Callable[[TileGrid, str | None], list[int]] | None = None,
                executor: Executor = SERIAL) -> TileSummary:
    """`gtauav tile`: open a mosaic and tile it into ``dataset``.

    Args:
        dataset: the dataset directory.
        mosaic: a GeoTIFF, or a plain image georeferenced by ``bounds`` in ``crs``.
        options: the tiling options.
        bounds: (minx, miny, maxx, maxy) metres for a plain image.
        crs: the CRS of ``bounds``, or with ``warp`` the CRS to warp to (default: the centre's UTM zone).
        warp: warp a mosaic in degrees to metres while tiling.
        overwrite: replace tiles made with other arguments.
        choose_zooms: (grid, crs_wkt) -> levels, when the levels are picked once the grid is known (--zooms auto).
        executor: SERIAL streams the levels here; another Executor (--dask) cuts them in stripes there, the same
            tiles.

    Returns:
        The run's TileSummary.
    """
    if warp and bounds:
        raise UsageError("--warp reads the file's own georeferencing; leave out --bounds")
    spec = MosaicSpec(str(mosaic), tuple(bounds) if bounds else None, crs, warp)
    with spec.open() as src:
        if choose_zooms is not None:
            options = replace(options, zooms=choose_zooms(grid_for(src, options.tile_size), src.crs_wkt))
        record = {"mosaic": str(mosaic), **options.record(), "bounds": list(bounds) if bounds else None, "crs": crs,
                  "warp": warp}
        return build_pyramid(src, dataset, options, overwrite=overwrite, command_args=record, executor=executor,
                             spec=replace(spec, path=str(Path(mosaic).resolve())))  # workers' cwd may differ


def write_tiles_table(dataset: Path, grid: TileGrid, rows: list[tuple], crs_wkt: str | None) -> None:
    """Write DATASET/tiles.parquet (tables/format.py TILES); bounds come from the grid.

    Args:
        dataset: the dataset directory.
        grid: the tile grid.
        rows: (zoom, offset, x, y, path relative to the dataset, valid fraction) per tile.
        crs_wkt: the grid's CRS, or None for a local metric frame.
    """
    zoom, offset, x, y, rel, frac = (np.array(c) for c in zip(*rows))
    zoom = zoom.astype(np.int16)
    offset = offset.astype(np.int16)
    x = x.astype(np.int32)
    y = y.astype(np.int32)
    minx = np.empty(len(rows))
    miny, maxx, maxy = np.empty_like(minx), np.empty_like(minx), np.empty_like(minx)
    gsd = np.empty_like(minx)
    for z in np.unique(zoom):
        for o in np.unique(offset[zoom == z]):
            sel = (zoom == z) & (offset == o)
            b = grid.tile_bounds_array(int(z), int(o), x[sel], y[sel])
            minx[sel], miny[sel], maxx[sel], maxy[sel] = b
            gsd[sel] = grid.gsd(int(z))
    tile_id = np.array([p.rsplit("/", 1)[-1].rsplit(".", 1)[0] for p in rel], dtype=object)
    geometry = shapely.box(minx, miny, maxx, maxy)
    write_dataset_table(
        dataset,
        "tiles",
        {
            "tile_id": tile_id.astype(str),
            "zoom": zoom,
            "offset": offset,
            "x": x,
            "y": y,
            "path": rel.astype(str),
            "minx": minx,
            "miny": miny,
            "maxx": maxx,
            "maxy": maxy,
            "center_x": (minx + maxx) / 2,
            "center_y": (miny + maxy) / 2,
            "gsd": gsd,
            "valid_fraction": np.asarray(frac, dtype=np.float32),
        },
        geometry=geometry,
        crs_wkt=crs_wkt,
    )
