"""Import UAV-VisLoc (real flights) as a multi-map dataset (`gtauav import visloc ROOT DATASET`).

The release: ROOT/satellite_coordinates_range.csv (also found as
"satellite_ coordinates_range.csv"; columns mapname, LT_lat_map, LT_lon_map,
RB_lat_map, RB_lon_map, region) and one folder per flight, ROOT/NN/ with
NN.csv (num, filename, date, lat, lon, height, Omega, Kappa, Phi1, Phi2),
satelliteNN.tif and drone/NN_XXXX.JPG. Each flight has its own map.

How the columns are read (docs/interop.md says why):
- lat, lon: the drone's position, which for these nadir photos is also the
  image centre on the ground (the release describes it both ways);
- height: metres above the ground (minus --ground-elevation where the user
  knows the release's height is above another reference);
- yaw: Phi1 by default (--yaw-column), the heading in degrees clockwise from
  north; the camera looks straight down (pitch -90, roll 0). Omega, Kappa and
  Phi2 are kept in visloc_poses.csv but do not enter the footprint: the
  release documents no axis convention for them;
- the camera: each photo's EXIF focal length, else --hfov (square pixels).
Maps are warped window by window to the UTM zone of their centre
(tiles/source.py: open_warped_mosaic); a map without georeferencing takes its
corners from the range file, and a map with both is checked against it.
Rows that cannot be used (a value that is no number, a missing photo, no
camera) go to rejects.parquet with their file and row, beside those the
pairing refuses.
"""

from __future__ import annotations

import csv
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
from pyarrow import csv as pacsv

from ..cores import default_workers
from ..dataset import Dataset
from ..errors import DatasetError, InputError, UsageError
from ..geo.crs import lonlat_to_dataset
from ..geo.terrain import open_dem
from ..log import get_logger
from ..pairing.build import PairOptions, build_pairs
from ..tables.atomic import atomic_path
from ..tables.format import TABLES, write_dataset_table
from ..tables.geoparquet import read_table
from ..tables.labels import Thresholds
from ..tables.lock import locked
from ..tables.manifest import MANIFEST_NAME, begin_section, commit_section, read_manifest
from ..tiles.maps import MAPS_DIR, combine_maps, map_dir
from ..tiles.source import open_warped_mosaic
from .photos import camera, read_photo

log = get_logger("import")

RANGE_FILE = "satellite_coordinates_range.csv"
FLIGHT_COLUMNS = ("num", "filename", "date", "lat", "lon", "height", "Omega", "Kappa", "Phi1", "Phi2")
RANGE_COLUMNS = ("mapname", "LT_lat_map", "LT_lon_map", "RB_lat_map", "RB_lon_map")
YAW_COLUMNS = ("Phi1", "Phi2", "Kappa", "none")
POSES_FILE = "visloc_poses.csv"


@dataclass
class VisLocOptions:
    """How to import UAV-VisLoc: levels, camera fallbacks, altitude reference, split, thresholds."""
    zooms: list[int] | None = None  # None: per map, the three levels around the footprint size
    tile_size: int = 256
    fmt: str = "jpg"
    hfov: float | None = None  # used where a photo's EXIF has no focal length
    yaw_column: str = "Phi1"
    ground_elevation: float = 0.0
    flights: list[str] | None = None
    split: str = "same-area"
    test_flights: list[str] | None = None
    test_fraction: float = 0.2
    seed: int = 0
    pos: float = Thresholds.pos
    semi: float = Thresholds.semi
    workers: int = field(default_factory=default_workers)  # threads tiling each map
    dem: Path | None = None  # heights read as above the DEM's datum (sea level), footprints on the DEM
    offsets: list[int] = field(default_factory=lambda: [0])

    def validate(self) -> None:
        """Refuse option values the import cannot use, with the flag named."""
        if self.yaw_column not in YAW_COLUMNS:
            raise UsageError(f"--yaw-column {self.yaw_column!r}: choose one of {', '.join(YAW_COLUMNS)}")
        if self.hfov is not None and not 0 < self.hfov < 180:
            raise UsageError(f"--hfov {self.hfov}: must lie in (0, 180) degrees")
        if self.test_flights is not None and self.split != "cross-area":
            raise UsageError("--test-maps needs --split cross-area")
        if self.dem is not None and self.ground_elevation:
            raise UsageError("give --dem (heights above its datum, the ground from the DEM) or --ground-elevation "
                             "(flat ground), not both")

    def record(self, root: Path) -> dict:
        """The options as dataset.json records them (with the release's resolved path)."""
        return {"root": str(Path(root).resolve())} | {k: str(v) if isinstance(v, Path) else v
                                                      for k, v in vars(self).items() if k != "workers"}


def flight_of_mapname(mapname: str) -> str:
    """'satellite03.tif' -> '03' (the flight folder the map belongs to)."""
    stem = Path(mapname.strip()).stem
    return stem[len("satellite"):] if stem.lower().startswith("satellite") else stem


def find_range_file(root: Path) -> Path | None:
    """The corner file, under its name or the release's variant with a space."""
    for p in sorted(Path(root).iterdir()):
        if p.is_file() and p.name.replace(" ", "").lower() == RANGE_FILE:
            return p
    return None


def _csv_rows(path: Path) -> tuple[list[str], list[list[str]]]:
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            rows = list(csv.reader(f, skipinitialspace=True))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read as CSV ({exc})") from exc
    if not rows:
        raise InputError(f"{path}: empty file")
    return [h.strip() for h in rows[0]], [r for r in rows[1:] if any(c.strip() for c in r)]


def _need_header(path: Path, header: list[str], needed, expected) -> dict[str, int]:
    missing = [c for c in needed if c not in header]
    if missing:
        raise InputError(
            f"{path}: row 1 (the header) lacks {', '.join(missing)}; it has {', '.join(header) or 'nothing'} "
            f"but a UAV-VisLoc file has {', '.join(expected)}"
        )
    return {c: header.index(c) for c in header}


def read_range_file(path: Path) -> dict[str, tuple[float, float, float, float]]:
    """flight -> (west, south, east, north) in degrees, from the LT (north-west) and RB (south-east) corners."""
    header, rows = _csv_rows(path)
    col = _need_header(path, header, RANGE_COLUMNS, RANGE_COLUMNS + ("region",))
    out = {}
    for i, r in enumerate(rows, start=2):
        try:
            name = r[col["mapname"]]
            north, west, south, east = (float(r[col[c]]) for c in RANGE_COLUMNS[1:])
        except (IndexError, ValueError) as exc:
            raise InputError(f"{path}: row {i}: {exc} (expected numbers in {', '.join(RANGE_COLUMNS[1:])})") from None
        if not (north > south and east > west):
            raise InputError(f"{path}: row {i} ({name}): the top-left corner ({north}, {west}) is not north-west "
                             f"of the bottom-right one ({south}, {east})")
        out[flight_of_mapname(name)] = (west, south, east, north)
    return out


@dataclass
class Flight:
    """One UAV-VisLoc flight: its name, folder, pose table and satellite mosaic."""
    name: str
    folder: Path
    table: Path
    satellite: Path


def find_flights(root: Path, only: list[str] | None) -> list[Flight]:
    """The flights under ``root`` (NN/NN.csv beside NN/satelliteNN.tif), or those named in ``only``."""
    flights = []
    for d in sorted(p for p in Path(root).iterdir() if p.is_dir()):
        table, sat = d / f"{d.name}.csv", d / f"satellite{d.name}.tif"
        if table.exists():
            if not sat.exists():
                raise InputError(f"{d}: has {table.name} but no {sat.name}")
            flights.append(Flight(d.name, d, table, sat))
    if not flights:
        raise InputError(f"{root}: no flight folder (NN/ with NN.csv and satelliteNN.tif)")
    if only:
        names = {f.name for f in flights}
        unknown = sorted(set(only) - names)
        if unknown:
            raise UsageError(f"--flights {unknown}: not in {root} (flights: {', '.join(sorted(names))})")
        flights = [f for f in flights if f.name in only]
    return flights


def _number(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(text)
    return v


def read_flight(flight: Flight, opts: VisLocOptions) -> tuple[list[dict], list[dict]]:
    """Pose rows (our poses format plus the release's own columns) and refused rows with reasons."""
    header, rows = _csv_rows(flight.table)
    needed = ["filename", "lat", "lon", "height"] + ([opts.yaw_column] if opts.yaw_column != "none" else [])
    col = _need_header(flight.table, header, needed, FLIGHT_COLUMNS)
    numeric = [c for c in ("lat", "lon", "height", "Omega", "Kappa", "Phi1", "Phi2") if c in col]
    poses, refused = [], []
    for i, r in enumerate(rows, start=2):
        name = r[col["filename"]].strip() if col["filename"] < len(r) else ""

        def refuse(reason):
            refused.append({"row": i, "image": name, "reason": reason, "source": str(flight.table)})

        if not name:
            refuse("filename is empty")
            continue
        values, bad = {}, None
        for c in numeric:
            text = r[col[c]].strip() if col[c] < len(r) else ""
            try:
                values[c] = _number(text)
            except ValueError:
                bad = f"{c} {text!r} is not a number"
                break
        if bad:
            refuse(bad)
            continue
        image = flight.folder / "drone" / name
        if not image.exists():
            refuse(f"photo {image} not found")
            continue
        try:
            hfov, vfov, w, h, source = _camera(image, opts.hfov)
        except InputError as exc:
            refuse(str(exc))
            continue
        poses.append({
            "image": name, "map": flight.name,
            "lat": values["lat"], "lon": values["lon"],
            "alt": values["height"] - opts.ground_elevation, **({"alt_ref": "asl"} if opts.dem else {}),
            "roll": 0.0, "pitch": -90.0, "yaw": values[opts.yaw_column] if opts.yaw_column != "none" else 0.0,
            "hfov": hfov, "vfov": vfov, "width": w, "height": h, "camera_source": source,
            "date": r[col["date"]].strip() if "date" in col and col["date"] < len(r) else "",
            **{f"visloc_{c.lower()}": values.get(c, np.nan) for c in ("Omega", "Kappa", "Phi1", "Phi2")},
            "source_row": i,
        })
    return poses, refused


def _camera(image: Path, hfov: float | None):
    """(hfov, vfov, width, height, source) by photos.camera's rules (EXIF/XMP focal length, else --hfov)."""
    photo = read_photo(image)
    h_fov, v_fov, source = camera(photo, hfov)
    return h_fov, v_fov, photo.width, photo.height, source


def auto_zooms(long_side_m: float, footprint_side_m: float) -> list[int]:
    """The level whose tiles are closest to the footprint's size (log scale), and its two neighbours."""
    z = max(0, int(round(math.log2(long_side_m / footprint_side_m))))
    return [k for k in (z - 1, z, z + 1) if k >= 0]


@locked("dataset")
def import_visloc(root: Path, dataset: Path, opts: VisLocOptions, overwrite: bool = False) -> "VisLocSummary":
    """`gtauav import visloc`: UAV-VisLoc as a dataset with one map per flight.

    Tiles each flight's map (warped to its UTM zone), writes DATASET/visloc_poses.csv, links the photos and
    pairs them.

    Args:
        root: the release (NN/NN.csv, NN/satelliteNN.tif, NN/drone/).
        dataset: the dataset to write; its writer lock is held.
        opts: the VisLocOptions.
        overwrite: replace a dataset imported with other arguments (the same ones resume).

    Returns:
        The VisLocSummary.

    Raises:
        InputError, DatasetError: naming the file, row or what is in the way; a refused import changes nothing.
    """
    opts.validate()
    root, dataset = Path(root), Path(dataset)
    if not root.is_dir():
        raise InputError(f"{root}: not a folder")
    flights = find_flights(root, opts.flights)
    range_file = find_range_file(root)
    corners = read_range_file(range_file) if range_file else {}
    _prepare(dataset, opts.record(root), overwrite)

    poses, refused = [], []
    for f in flights:
        p, r = read_flight(f, opts)
        poses += p
        refused += r
        if not p:
            log.warning(f"{f.table}: no usable row ({len(r)} refused)")
    if not poses:
        first = refused[0] if refused else {"reason": "no rows"}
        raise InputError(f"{root}: no usable pose in any flight; first reason: {first['reason']}")

    dataset.mkdir(parents=True, exist_ok=True)  # every refusal above: a refused import changes nothing
    begin_section(dataset, "import", {"from": "UAV-VisLoc", "arguments": opts.record(root)})
    names = [f.name for f in flights if _tile_flight(dataset, f, [p for p in poses if p["map"] == f.name],
                                                       corners.get(f.name), opts, overwrite)]
    combine_maps(dataset, names)

    _link_photos(dataset, flights, poses, overwrite)
    poses_path = dataset / POSES_FILE
    _write_csv(poses_path, poses)
    pair_opts = PairOptions(pos=opts.pos, semi=opts.semi, split=opts.split, test_fraction=opts.test_fraction,
                            test_maps=opts.test_flights, seed=opts.seed, dem=opts.dem)
    summary = build_pairs(dataset, poses_path, pair_opts, overwrite=True)
    _append_rejects(dataset, refused)
    commit_section(dataset, "import", {
        "conventions": {
            "position": "lat, lon: the drone's position (= the nadir image centre)",
            "alt": ("height, above the DEM's datum (alt_ref asl; the ground from the DEM)" if opts.dem else
                    f"height - {opts.ground_elevation:g} m (taken as metres above the ground)"),
            "yaw": f"{opts.yaw_column} (degrees clockwise from north)" if opts.yaw_column != "none" else "0",
            "pitch_roll": "-90, 0 (nadir); Omega, Kappa, Phi2 kept in visloc_poses.csv, not used",
            "camera": "EXIF focal length, else --hfov",
        },
        "range_file": str(range_file) if range_file else None,
        "refused_by_import": len(refused),
    })
    return VisLocSummary(names, len(poses) + len(refused), len(refused), summary)


def _tile_flight(dataset: Path, f: "Flight", poses: list[dict], corners, opts: VisLocOptions, overwrite: bool) -> bool:
    """Tile one flight's map into DATASET/maps/NAME (zooms from its poses' footprints unless given); False when
    the flight has no usable pose, and so no map."""
    from ..tiles.pyramid import TileOptions, build_pyramid

    if not poses:
        return False
    if corners is None:
        log.info(f"{f.satellite}: no row in the range file; using the GeoTIFF's own georeferencing")
    with open_warped_mosaic(f.satellite, corners) as mosaic:
        zooms = opts.zooms
        if zooms is None:
            above = _above_ground(poses, mosaic, opts.dem)
            side = np.median([2 * a * math.sqrt(math.tan(math.radians(p["hfov"]) / 2)
                                                * math.tan(math.radians(p["vfov"]) / 2)) for a, p in zip(above, poses)])
            zooms = auto_zooms(max(mosaic.width_m, mosaic.height_m), float(side))
        tile_opts = TileOptions(zooms=zooms, tile_size=opts.tile_size, offsets=opts.offsets, fmt=opts.fmt,
                                workers=opts.workers)
        summary = build_pyramid(mosaic, map_dir(dataset, f.name), tile_opts, overwrite=overwrite,
                                command_args={"import": "visloc", "mosaic": str(f.satellite)})
    log.info(f"map {f.name}: {summary.total} tiles at zooms {zooms}"
             + (" (up to date)" if summary.up_to_date else f" in {summary.seconds:.1f} s"))
    return True


def _above_ground(poses: list[dict], mosaic, dem: Path | None) -> np.ndarray:
    """Each pose's height above the ground under it: its alt on flat ground, alt less the DEM's height there
    with --dem (for the zoom estimate only; pairing casts the footprints on the DEM itself)."""
    alt = np.array([p["alt"] for p in poses], np.float64)
    if dem is None:
        return alt
    terrain = open_dem(dem, mosaic.crs_wkt, mosaic.bounds)
    x, y = lonlat_to_dataset(np.array([p["lon"] for p in poses]), np.array([p["lat"] for p in poses]),
                             mosaic.crs_wkt, "visloc poses")
    above = alt - terrain.height(x, y)
    return np.where(np.isfinite(above) & (above > 0), above, alt)


@dataclass
class VisLocSummary:
    """What an import of UAV-VisLoc did: the maps tiled, pose rows read and refused, the pairing."""

    maps: list[str]
    poses: int
    refused_by_import: int
    pairing: object  # pairing.build.PairSummary

    def lines(self) -> list[str]:
        """The summary `gtauav import visloc` logs."""
        return [f"{len(self.maps)} maps ({', '.join(self.maps)}); {self.refused_by_import} of {self.poses} rows "
                "refused while reading (see rejects.parquet)", *self.pairing.lines()]


def _prepare(dataset: Path, record: dict, overwrite: bool) -> None:
    man = read_manifest(dataset)
    if not man:
        return
    if man.get("import", {}).get("arguments") == record:
        log.info(f"{dataset}: resuming an import with the same arguments")
        return
    if not overwrite:
        raise DatasetError(f"{dataset} already holds a dataset (other arguments); pass --overwrite to replace it")
    shutil.rmtree(dataset / MAPS_DIR, ignore_errors=True)
    for name in [TABLES[t].file for t in ("tiles", "queries", "pairs", "rejects")] + [POSES_FILE, MANIFEST_NAME]:
        (dataset / name).unlink(missing_ok=True)


def _link_photos(dataset: Path, flights: list[Flight], poses: list[dict], overwrite: bool) -> None:
    """DATASET/drone/images/NAME -> ROOT/NN/drone/NAME, one link per photo (never a copy)."""
    folders = {f.name: f.folder for f in flights}
    images = Dataset(dataset).drone_images
    images.mkdir(parents=True, exist_ok=True)
    for p in poses:
        target = (folders[p["map"]] / "drone" / p["image"]).resolve()
        link = images / p["image"]
        if link.is_symlink():
            if Path(os.readlink(link)) == target:
                continue
            if not overwrite:
                raise DatasetError(f"{link} links elsewhere; pass --overwrite")
            link.unlink()
        elif link.exists():
            raise DatasetError(f"{link} is a real file; move it away (it is never deleted)")
        link.symlink_to(target)


def _write_csv(path: Path, rows: list[dict]) -> None:
    with atomic_path(path) as tmp:
        pacsv.write_csv(pa.Table.from_pylist(rows), tmp)


def _append_rejects(dataset: Path, refused: list[dict]) -> None:
    if not refused:
        return
    path = Dataset(dataset).table_path("rejects")
    old = read_table(path, ("row", "image", "reason", "source")).select(
        ["row", "image", "reason", "source"])
    new = pa.table({"row": pa.array([r["row"] for r in refused], pa.int64()),
                    "image": [r["image"] for r in refused], "reason": [r["reason"] for r in refused],
                    "source": [r["source"] for r in refused]})
    merged = pa.concat_tables([new, old.cast(new.schema)])
    write_dataset_table(dataset, "rejects", {c: merged.column(c) for c in merged.column_names})
