"""`Dataset`: one object for a dataset directory, checked against the files it stands for."""

import json
import os
from pathlib import Path

import pytest

from gtauav_build.dataset import Dataset
from gtauav_build.errors import DatasetError, UsageError
from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses
from gtauav_build.tiles.grid import TileGrid

from .conftest import invoke, smooth_rgb, write_geotiff


@pytest.fixture
def tiled(tmp_path):
    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(256, 256), x0=1000.0, y0=5000.0, res=(2.0, 2.0))
    ds = tmp_path / "ds"
    assert invoke("-q", "tile", src, ds, "--zooms", "1-2", "--tile-size", "64").exit_code == 0
    return ds


def test_paths_manifest_and_grid_are_the_directorys(tiled):
    ds = Dataset(tiled)
    assert Path(ds) == tiled and os.fspath(ds) == str(tiled)  # path-like: functions taking paths take it
    assert ds.table_path("tiles") == tiled / "tiles.parquet" and ds.image("a.png") == tiled / "drone" / "images" / "a.png"
    man = json.loads((tiled / "dataset.json").read_text())
    assert ds.manifest == man and not ds.is_multi_map
    assert ds.grid() == TileGrid.from_dict(man["tiles"]["grid"]) and ds.crs_wkt() == man["tiles"]["crs_wkt"]
    assert [m.name for m in ds.maps()] == [None]
    assert ds.read("tiles", ["tile_id"]).num_rows == man["tiles"]["tile_count"]
    with pytest.raises(UsageError, match="no map '07'"):
        ds.grid("07")
    with pytest.raises(UsageError, match="no table"):
        ds.table_path("nope")


def test_stage_states_say_what_to_run(tiled, tmp_path):
    ds = Dataset(tiled)
    assert ds.require("tiles")["tiles"]["status"] == "complete"
    with pytest.raises(DatasetError, match="not paired yet; run `gtauav pair"):
        ds.require("pairing")
    with pytest.raises(DatasetError, match="queries.parquet not found; run `gtauav pair"):
        ds.read("queries")
    with pytest.raises(DatasetError, match="run `gtauav validate"):
        ds.read_flags()
    poses = tmp_path / "poses.csv"
    write_poses(poses, sample_poses((1000, 4488, 1512, 5000), 40, seed=1, ranges=PoseRanges(alt=(60, 150))))
    assert invoke("-q", "pair", tiled, "--poses", poses).exit_code == 0
    assert ds.reload()["pairing"]["status"] == "complete" and ds.require("pairing") is ds.manifest
    # the manifest is read once: a change on disk shows after reload()
    man = json.loads((tiled / "dataset.json").read_text())
    man["pairing"]["status"] = "in-progress"
    (tiled / "dataset.json").write_text(json.dumps(man))
    ds.require("pairing")
    with pytest.raises(DatasetError, match="pairing was interrupted"):
        ds.reload() and ds.require("pairing")


def test_read_names_missing_columns(tiled):
    ds = Dataset(tiled)
    assert ds.read("tiles").num_rows == ds.read("tiles", ["zoom"]).num_rows > 0
    with pytest.raises(Exception, match="missing column"):
        ds.read("tiles", ["zoom", "no_such_column"])


def test_no_table_can_send_a_reader_outside_the_dataset(tmp_path):
    """A tile path or image name of '../...' or an absolute path is refused by the one place that turns
    table values into paths (Dataset.image, Dataset.tile_image), naming the table and the value."""
    from gtauav_build.dataset import Dataset
    from gtauav_build.errors import DatasetError

    ds = Dataset(tmp_path)
    for bad in ("../secret/x.png", "/etc/passwd", "maps/../../x.png", "C:\\\\x.png"):
        with pytest.raises(DatasetError, match="tiles.parquet: tile path"):
            ds.tile_image(bad)
        with pytest.raises(DatasetError, match="queries.parquet: image"):
            ds.image(bad)
    assert ds.tile_image("maps/03/satellite/1_0_0_0.png") == tmp_path / "maps/03/satellite/1_0_0_0.png"
    assert ds.image("sub/DJI_0001.JPG") == tmp_path / "drone" / "images" / "sub/DJI_0001.JPG"
