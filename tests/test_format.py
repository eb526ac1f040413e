"""tables/format.py owns the tables: what gtauav writes has the documented columns and types, and
docs/formats.md shows exactly the format's column tables."""

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gtauav_build.errors import DatasetError
from gtauav_build.tables.format import TABLES, Columns, format_markdown, markdown_table, write_dataset_table
from gtauav_build.tables.reports import ABLATION, FIXES, LOCALIZED_TABLE, Report, check_written, markdown_folders

from .conftest import invoke
from .test_interop import gta_root

DOCS = Path(__file__).resolve().parents[1] / "docs" / "formats.md"


def test_brace_names_expand_as_written():
    assert Columns("corner_{tl,br}_{x,y}", pa.float64(), "").expand() == [
        "corner_tl_x", "corner_tl_y", "corner_br_x", "corner_br_y"]
    assert Columns("minx, miny, maxx", pa.float64(), "").expand() == ["minx", "miny", "maxx"]


@pytest.mark.parametrize("name", sorted(TABLES))
def test_the_docs_hold_the_formats_column_table(name):
    assert markdown_table(name) in DOCS.read_text(), f"docs/formats.md: regenerate the {name} table"


def test_the_docs_hold_every_run_folder():
    """docs/formats.md's "Run folders" is tables/reports.py's markdown_folders(), word for word."""
    assert markdown_folders() in DOCS.read_text(), "docs/formats.md: regenerate the run folders from markdown_folders()"
    localization = (DOCS.parent / "localization.md").read_text()
    assert format_markdown(LOCALIZED_TABLE) in localization, "docs/localization.md: regenerate localized.parquet's table"


def test_a_report_table_of_other_types_is_refused_naming_the_column(tmp_path):
    """A fixes.parquet whose inliers are text (another tool's file, or an older writer's) is refused when read,
    and a writer that writes a column the format lacks is stopped."""
    out = tmp_path / "fixes"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    pq.write_table(pa.table({"image": ["a.jpg"], "localized": [True], "inliers": ["many"]}), out / "fixes.parquet")
    with pytest.raises(DatasetError, match="column inliers is string, the format says int64; rerun `gtauav locate`"):
        Report(out, FIXES).table("fixes.parquet")
    pq.write_table(pa.table({"image": ["a.jpg"], "is_good": [1]}), out / "fixes.parquet")
    with pytest.raises(ValueError, match="column is_good is not in the format.*column lat is missing"):
        check_written(out / "fixes.parquet")


def test_runs_parquet_takes_any_scalar_factor_or_figure_and_nothing_else(tmp_path):
    """runs.parquet's columns beyond the declared ones are named by the grid (its factors) and by eval (its
    figures): any name of a scalar type passes, a list does not, and the declared ones keep their types."""
    out = tmp_path / "abl"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    fixed = {"config": ["baseline", "freeze=3"], "seed": [0, 0], "epochs": [2, 2], "steps": [8, 8],
             "train_seconds": [1.0, 2.0], "wall_seconds": [3.0, 4.0], "images_per_s": [5.0, 6.0]}
    pq.write_table(pa.table({**fixed, "freeze": [None, 3], "sampler": ["mes", None], "recall@1": [0.1, 0.2],
                             "grad_cache": [False, True]}), out / "runs.parquet")
    check_written(out / "runs.parquet")
    assert Report(out, ABLATION).table("runs.parquet")["freeze"].to_pylist() == [None, 3]
    pq.write_table(pa.table({**fixed, "recall@k": [[0.1], [0.2]]}), out / "runs.parquet")
    with pytest.raises(DatasetError, match="column recall@k is list<.*double>, the format.s .* take string"):
        Report(out, ABLATION).table("runs.parquet")
    pq.write_table(pa.table({**fixed, "seed": ["0", "0"]}), out / "runs.parquet")
    with pytest.raises(ValueError, match="column seed is string, the format says int64"):
        check_written(out / "runs.parquet")
    pq.write_table(pa.table({k: v for k, v in fixed.items() if k != "config"}), out / "runs.parquet")
    with pytest.raises(ValueError, match="column config is missing"):
        check_written(out / "runs.parquet")


def _check_written(path: Path, name: str, geometry: bool) -> set:
    """Every column of the file is in the format with its type; returns the columns present."""
    schema = pq.read_schema(path)
    fields = TABLES[name].fields()
    geo = TABLES[name].geometry
    for f in schema:
        if geo is not None and f.name == geo.names:
            assert pa.types.is_binary(f.type)
            continue
        assert f.name in fields, f"{path}: column {f.name} is not in tables/format.py"
        assert f.type == fields[f.name].type, f"{path}: {f.name} is {f.type}, the format says {fields[f.name].type}"
    assert set(TABLES[name].required()) <= set(schema.names)
    assert (geo is not None and geo.names in schema.names) == geometry
    return set(schema.names)


def test_pair_writes_the_documented_columns_and_types(small_dataset):
    for name in ("tiles", "queries", "pairs", "rejects"):
        present = _check_written(small_dataset / TABLES[name].file, name, TABLES[name].geometry is not None)
        if name == "queries":  # pair writes every camera column
            assert {"fx", "corner_bl_y", "n_semipositive", "pose_digest"} <= present and "map" not in present


def test_import_game4loc_writes_the_same_format(tmp_path):
    root, _ = gta_root(tmp_path)
    ds = tmp_path / "ds"
    assert invoke("-q", "import", "game4loc", root, ds).exit_code == 0
    present = _check_written(ds / "queries.parquet", "queries", True)
    assert "source_metadata" in present and "fx" not in present
    for name in ("tiles", "pairs", "rejects"):
        _check_written(ds / TABLES[name].file, name, TABLES[name].geometry is not None)


def test_a_writer_with_a_column_the_format_lacks_is_stopped(tmp_path):
    row = {"row": np.array([1]), "image": ["a.png"], "reason": ["why"], "source": ["p.csv"]}
    with pytest.raises(ValueError, match="colour"):
        write_dataset_table(tmp_path, "rejects", {**row, "colour": ["red"]})
    with pytest.raises(ValueError, match="source"):
        write_dataset_table(tmp_path, "rejects", {k: v for k, v in row.items() if k != "source"})
    assert not (tmp_path / "rejects.parquet").exists()
    write_dataset_table(tmp_path, "rejects", {**row, "row": np.array([1], np.int16)})  # cast to the format's int64
    assert pq.read_schema(tmp_path / "rejects.parquet").field("row").type == pa.int64()


def test_a_column_name_means_one_kind_of_value_in_every_table():
    kinds = {}
    for name, fmt in TABLES.items():
        for column, c in fmt.fields().items():
            kind = "text" if pa.types.is_string(c.type) else "number"
            assert kinds.setdefault(column, (kind, name))[0] == kind, f"{column}: {kind} in {name}, not in {kinds[column][1]}"


@pytest.mark.parametrize("rows", [0, 3, 11, 40])
def test_a_table_streamed_in_pieces_is_the_file_written_at_once(tmp_path, monkeypatch, rows):
    """DatasetTableStream (pairing ten million poses) holds rows back to whole row groups: with row groups of 8 and
    pieces of 5, 0 and 7 rows, queries (WKB and GeoParquet metadata) and rejects are the bytes of
    write_dataset_table, and the file has the row groups pq.write_table gives."""
    import hashlib

    import shapely

    from gtauav_build.tables import geoparquet
    from gtauav_build.tables.format import DatasetTableStream
    from gtauav_build.tables.geoparquet import encode_geometry

    monkeypatch.setattr(geoparquet, "ROW_GROUP", 8)
    rng = np.random.default_rng(rows)
    x, y = rng.random(rows) * 100, rng.random(rows) * 100
    polys = shapely.box(x, y, x + 1, y + 1) if rows else np.array([], dtype=object)
    rejects = {"row": np.arange(rows) + 1, "image": np.array([f"im{i}.jpg" for i in range(rows)], dtype=object),
               "reason": np.array(["alt is NaN" if i % 3 else f"yaw {i}" for i in range(rows)], dtype=object),
               "source": np.full(rows, "poses.csv")}
    whole, pieces = tmp_path / "whole", tmp_path / "pieces"
    write_dataset_table(whole, "rejects", rejects)
    tiles = tile_columns(rows)
    write_dataset_table(whole, "tiles", tiles, geometry=polys, crs_wkt=None)
    cuts = np.cumsum([0, 5, 0, 7] * (rows // 12 + 1))
    cuts = np.unique(np.clip(np.append(cuts, rows), 0, rows))
    geometry = encode_geometry([polys])
    with DatasetTableStream(pieces, "rejects") as a, DatasetTableStream(pieces, "tiles", geometry) as b:
        for lo, hi in zip(np.r_[0, cuts[:-1]], cuts) if rows else [(0, 0)]:
            a.write({k: v[lo:hi] for k, v in rejects.items()})
            b.write({k: v[lo:hi] for k, v in tiles.items()}, encode_geometry([polys[lo:hi]]).wkb)
        assert not (pieces / "rejects.parquet").exists()  # renamed into place only at the end
    for name in ("rejects", "tiles"):
        digest = [hashlib.sha256((d / f"{name}.parquet").read_bytes()).hexdigest() for d in (whole, pieces)]
        assert digest[0] == digest[1], name
        assert pq.ParquetFile(pieces / f"{name}.parquet").metadata.num_row_groups == max(1, -(-rows // 8))


def tile_columns(rows: int) -> dict:
    """A tile table's columns for ``rows`` made-up tiles."""
    i = np.arange(rows)
    return {"tile_id": np.array([f"4_0_{k}_0" for k in i], dtype=object), "zoom": np.full(rows, 4),
            "offset": np.zeros(rows, int), "x": i, "y": np.zeros(rows, int),
            "path": np.array([f"satellite/4_0_{k}_0.png" for k in i], dtype=object),
            "minx": i * 1.0, "miny": i * 0.0, "maxx": i + 1.0, "maxy": i * 0.0 + 1, "center_x": i + 0.5,
            "center_y": i * 0.0 + 0.5, "gsd": np.full(rows, 0.25), "valid_fraction": np.full(rows, 1.0)}


def test_a_stream_left_by_an_error_leaves_nothing(tmp_path):
    from gtauav_build.tables.format import DatasetTableStream

    with pytest.raises(RuntimeError), DatasetTableStream(tmp_path, "rejects") as out:
        out.write({"row": [1], "image": ["a.jpg"], "reason": ["r"], "source": ["p.csv"]})
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("k", [4, 33])
def test_footprint_wkb_is_shapelys_to_the_byte(k):
    """polygon_wkb writes the queries' footprints from their coordinates (4 corners on flat ground, an outline on
    terrain): the bytes, types and bounding box of shapely's polygons encoded by encode_geometry, -0.0 and UTM-size
    coordinates included."""
    import shapely

    from gtauav_build.tables.geoparquet import encode_geometry, polygon_wkb

    rng = np.random.default_rng(k)
    rings = rng.normal(0, 500, (50, k, 2)) + [[[6.5e5, 5.3e6]]]
    rings[3, 1] = [-0.0, 0.0]
    ours = polygon_wkb(rings)
    ref = encode_geometry([shapely.polygons(np.concatenate([rings, rings[:, :1]], axis=1))])
    assert ours.wkb.to_pylist() == ref.wkb.to_pylist()
    assert (ours.types, ours.bbox) == (ref.types, ref.bbox)
    assert polygon_wkb(np.zeros((0, k, 2))).wkb.to_pylist() == [] and polygon_wkb(np.zeros((0, k, 2))).bbox is None
