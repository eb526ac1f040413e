"""A dataset directory as one object: its paths, its manifest (read once), its maps and grids, and
the state of its stages (docs/formats.md).

    ds = Dataset("DATASET")
    ds.require("pairing")                 # one line saying what is unfinished, stale or mixed, and the fix
    q = ds.read("queries", ["query_id", "split"])   # the table; these columns must be in it
    ds.maps(), ds.grid("03"), ds.is_multi_map, ds.image("000042.png")

A Dataset is path-like (``os.fspath``), so functions that take a path take it too.
"""

from __future__ import annotations

import re
from pathlib import Path

from .errors import DatasetError, UsageError
from .tables.flags import read_flags
from .tables.format import TABLES as FORMATS
from .tables.geoparquet import read_table
from .tables.manifest import MANIFEST_NAME, file_fingerprint, read_manifest, require_paired
from .tables.schema import check_columns
from .tiles.grid import TileGrid
from .tiles.maps import MapInfo, dataset_maps, is_multi_map, lonlat_wkt

TABLES = {name: fmt.file for name, fmt in FORMATS.items()}
STAGES = ("tiles", "pairing")


class Dataset:
    """One dataset directory. The manifest is read on first use and kept; :meth:`reload` rereads it."""

    def __init__(self, path):
        self.path = Path(path)
        self._manifest: dict | None = None

    @classmethod
    def of(cls, dataset) -> "Dataset":
        """``dataset`` itself when it is a Dataset (its manifest already read), else one for that path."""
        return dataset if isinstance(dataset, cls) else cls(dataset)

    def __fspath__(self) -> str:
        return str(self.path)

    def __repr__(self) -> str:
        return f"Dataset({str(self.path)!r})"

    def __str__(self) -> str:  # reports and messages name the folder, not the object
        return str(self.path)

    # paths
    def table_path(self, name: str) -> Path:
        """DATASET/<name>.parquet for one of tiles, queries, pairs, rejects, flags."""
        if name not in TABLES:
            raise UsageError(f"no table {name!r} in a dataset (tables: {', '.join(TABLES)})")
        return self.path / TABLES[name]

    @property
    def manifest_path(self) -> Path:
        """DATASET/dataset.json."""
        return self.path / MANIFEST_NAME

    @property
    def drone_images(self) -> Path:
        """DATASET/drone/images/, the drone views."""
        return self.path / "drone" / "images"

    def image(self, name: str) -> Path:
        """A drone image by its queries.image name; a name that leads out of drone/images is a DatasetError."""
        if why := unsafe_name(str(name)):
            raise DatasetError(f"{self.table_path('queries')}: image {str(name)!r} {why}; the table was not written by "
                               "gtauav, or was edited: pair again")
        return self.drone_images / name

    def tile_image(self, path: str, table: Path | None = None) -> Path:
        """A tile image by its tiles.path (relative to the dataset, maps/NN/... in multi-map datasets); a path
        that leads out of the dataset is a DatasetError naming ``table`` (default the dataset's tile table), so
        no table can make a reader open files elsewhere."""
        if why := unsafe_name(str(path)):
            raise DatasetError(f"{table or self.table_path('tiles')}: tile path {str(path)!r} {why}; the table was "
                               "not written by gtauav, or was edited: "
                               + ("tile again" if table is None else "rebuild it with `gtauav index`"))
        return self.path / path

    def refuse_as_output(self, out: Path) -> None:
        """A report folder may not be the dataset itself or one of its own folders (its files would mix
        with the dataset's): a UsageError naming --out."""
        out = Path(out).resolve()
        own = [self.path.resolve()] + [self.path.resolve() / d for d in ("satellite", "drone", "maps")]
        if any(out == p or (p != own[0] and out.is_relative_to(p)) for p in own):
            raise UsageError(f"--out {out}: that is the dataset {self.path} or one of its own folders; give a "
                             "report folder of its own (e.g. beside the dataset)")

    # tables
    def read(self, name: str, required: list[str] | tuple = ()):
        """One table as a pyarrow Table; ``required`` columns missing from it are a one-line error."""
        path = self.table_path(name)
        if not path.exists():
            raise DatasetError(f"{path} not found; {_builder(name, self.path)}")
        table = read_table(path, required, what=f"{name} table")
        check_columns(table, path, f"the table was not written by gtauav, or was edited: {_builder(name, self.path)}")
        return table

    def fingerprints(self, names=("pairs", "queries")) -> dict:
        """{table: {size, sampled_sha256}} of the named tables: what a run or a report was computed on, so a
        later reader can tell that the tables were replaced since (modification times left out: a copy keeps
        its identity)."""
        out = {}
        for name in names:
            path = self.table_path(name)
            if not path.exists():
                raise DatasetError(f"{path} not found; {_builder(name, self.path)}")
            out[name] = {k: v for k, v in file_fingerprint(path).items() if k != "mtime_ns"}
        return out

    # manifest
    @property
    def manifest(self) -> dict:
        """dataset.json as a dict, read on first use (a missing manifest is a one-line error)."""
        if self._manifest is None:
            self._manifest = read_manifest(self.path, required=True)
        return self._manifest

    def reload(self) -> dict:
        """Reread dataset.json (after a writer changed it) and return it."""
        self._manifest = None
        return self.manifest

    def section(self, name: str) -> dict:
        """One manifest section ("tiles", "pairing", "import", ...); {} when absent."""
        return self.manifest.get(name) or {}

    @property
    def is_multi_map(self) -> bool:
        """True when the dataset holds several maps (one per flight, e.g. UAV-VisLoc)."""
        return is_multi_map(self.manifest)

    def maps(self) -> list[MapInfo]:
        """The maps in manifest order; a single-map dataset has one, named None."""
        return dataset_maps(self.manifest)

    def map(self, name: str | None = None) -> MapInfo:
        """One map by name; None picks the only map of a single-map dataset."""
        maps = self.maps()
        for m in maps:
            if m.name == name:
                return m
        if name is None and len(maps) == 1:
            return maps[0]
        if name is None:  # exit 1, as `gtauav show map` always gave
            raise DatasetError(f"{self.path}: holds {len(maps)} maps; pick one with --map "
                             f"({', '.join(str(m.name) for m in maps)})")
        raise UsageError(f"{self.path}: no map {name!r} (maps: {', '.join(str(m.name) for m in maps)})")

    def grid(self, map_name: str | None = None) -> TileGrid:
        """The tile grid of a map (see :meth:`map`)."""
        return self.map(map_name).grid

    @property
    def geometry_crs(self) -> str | None:
        """The CRS of the tables' geometry columns: the map's own, or lon/lat (OGC:CRS84) for several maps."""
        return lonlat_wkt() if self.is_multi_map else self.maps()[0].crs_wkt

    def crs_wkt(self, map_name: str | None = None) -> str | None:
        """The CRS of a map as WKT; None for a local metric frame."""
        return self.map(map_name).crs_wkt

    # stages
    def require(self, stage: str) -> dict:
        """The manifest when ``stage`` is complete and consistent with the stages below it; else the
        one-line error naming what is wrong and the command that mends it."""
        if stage == "pairing":
            return require_paired(self.path, self.manifest)
        if stage == "tiles":
            if self.section("tiles").get("status") != "complete":
                raise DatasetError(f"{self.path}: tiling is unfinished (interrupted or running); "
                                   "rerun `gtauav tile` to finish it")
            return self.manifest
        raise UsageError(f"no stage {stage!r} (stages: {', '.join(STAGES)})")

    def read_flags(self) -> dict[str, set]:
        """Ids `gtauav validate` flagged, by kind ('query', 'tile')."""
        return read_flags(self.path, self.section("tiles").get("version"))


_CONTROL = re.compile("[\x00-\x1f\x7f]")  # control characters (a regex: a million names in a second)


def unsafe_name(name: str, inside: str = "the dataset") -> str | None:
    """Why a name read from a table or a pose file may not be used as a path inside a dataset (None when
    it may): control characters, no file name, absolute, or climbing out with '..'. Checked on the text, so
    links inside the dataset
    (photos linked in by `poses from-images --dataset`) still work."""
    if _CONTROL.search(name):
        return "holds a control character (NUL, newline, ...); give a plain file name"
    last = name.replace("\\", "/").rsplit("/", 1)[-1]
    if last in ("", ".", "..") or last.startswith("."):
        return "names no file (a folder, '.', or a hidden name starting with '.'); give a file name such as 000001.png"
    if name.startswith(("/", "\\")) or (len(name) > 1 and name[1] == ":"):
        return f"is an absolute path; give a name inside {inside}"
    if ".." in name and any(part == ".." for part in name.replace("\\", "/").split("/")):
        return f"climbs out of the dataset with '..'; give a name inside {inside}"
    return None


def _builder(table: str, path: Path) -> str:
    return {"tiles": f"run `gtauav tile MOSAIC {path}` first",
            "queries": f"run `gtauav pair {path} --poses FILE` first",
            "pairs": f"run `gtauav pair {path} --poses FILE` first",
            "rejects": f"run `gtauav pair {path} --poses FILE` first",
            "flags": f"run `gtauav validate {path}` first"}[table]
