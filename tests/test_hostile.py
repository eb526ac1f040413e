"""Files that would hang, exhaust memory or smuggle paths (#24 items 13, 14, 15, 16): each ends in a one-line
refusal naming the file, quickly and in bounded memory."""

import os
import re
import shutil
import signal
import struct
import zlib

import cv2
import numpy as np
import pytest

from gtauav_build.errors import InputError
from gtauav_build.learn.data import ImageCache
from gtauav_build.quality.validate import validate
from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses
from gtauav_build.tables.images import MAX_DECODED_PIXELS, read_image

from .conftest import invoke, smooth_rgb, write_geotiff


@pytest.fixture(autouse=True)
def no_hang():
    """A reader that blocks (a FIFO opened for reading) fails the test instead of hanging the suite."""
    def stop(*_):
        raise TimeoutError("blocked: a reader opened something that never answers")

    old = signal.signal(signal.SIGALRM, stop)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def forged_png(path, width, height):
    """A real 8 x 8 PNG whose IHDR (and its CRC) then claims width x height, as a crafted file does."""
    cv2.imwrite(str(path), np.full((8, 8, 3), 90, np.uint8))
    data = bytearray(path.read_bytes())
    assert data[12:16] == b"IHDR"
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    path.write_bytes(bytes(data))
    return path


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hostile")
    src = write_geotiff(tmp / "m.tif", smooth_rgb(256, 256, 4), x0=1000.0, y0=5000.0, res=(1.0, 1.0))
    ds = tmp / "ds"
    assert invoke("-q", "tile", src, ds, "--zooms", "1-2", "--tile-size", "64").exit_code == 0
    poses = tmp / "poses.csv"
    write_poses(poses, sample_poses((1000, 4744, 1256, 5000), 12, seed=2,
                                        ranges=PoseRanges(alt=(50, 80), width=64, height=48)))
    assert invoke("-q", "render", ds, "--mosaic", src, "--poses", poses).exit_code == 0
    assert invoke("-q", "pair", ds, "--poses", poses).exit_code == 0
    return ds


@pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")
def test_image_readers_refuse_fifos_and_declared_sizes_before_decoding(tmp_path):
    os.mkfifo(tmp_path / "pipe.png")
    huge = forged_png(tmp_path / "huge.png", 20000, 20000)  # 400 Mpx: past Pillow's own bomb limit
    big = forged_png(tmp_path / "big.png", 12500, 12500)  # 156 Mpx: under Pillow's limit, over what we decode
    assert 12500 * 12500 > MAX_DECODED_PIXELS
    with pytest.raises(InputError, match="is a FIFO, not an image file"):
        read_image(tmp_path / "pipe.png")
    with pytest.raises(InputError, match="huge.png: its header declares too many pixels"):
        read_image(huge)
    with pytest.raises(InputError, match=r"big.png: 12500 x 12500 pixels \(156 Mpx\) would decode to more than"):
        ImageCache(64).get(big)  # what train and eval decode through
    # a JPEG that big decodes reduced, within the budget: a 48 Mpx camera photo is fine
    cv2.imwrite(str(tmp_path / "photo.jpg"), np.full((3000, 4000, 3), 100, np.uint8))
    assert read_image(tmp_path / "photo.jpg", min_side=256).shape == (375, 500, 3)


def test_validate_names_hostile_and_wrong_sized_files(built, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(built, ds, symlinks=True)
    views = sorted((ds / "drone" / "images").iterdir())
    views[0].unlink()
    os.mkfifo(views[0])
    forged_png(views[1], 20000, 20000)
    tile = sorted((ds / "satellite").iterdir())[0]
    cv2.imwrite(str(tile), np.full((57, 100, 3), 80, np.uint8))  # a tile replaced by an image of another size
    errors = [f for f in validate(ds).errors if f.check == "files"]
    text = " | ".join(f.message + " " + " ".join(f.ids) for f in errors)
    assert "2 drone image(s) do not decode" in text and views[0].stem in text and views[1].stem in text
    assert "not the grid's tile size" in text and f"{tile.stem} (100 x 57)" in text
    r = invoke("eval", ds, "--out", tmp_path / "ev", "--backbone", "resnet18", "--img-size", "32")
    assert r.exit_code == 1 and "Traceback" not in r.output and len(r.output) < 600


def test_tile_refuses_a_forged_mosaic_header_and_absurd_zooms(tmp_path):
    import rasterio
    from rasterio.transform import from_origin

    forged = tmp_path / "forged.tif"  # 65000 x 65000 declared, one block written: under 1 MB on disk
    with rasterio.open(forged, "w", driver="GTiff", width=65000, height=65000, count=3, dtype="uint8",
                       crs="EPSG:32633", transform=from_origin(500000, 4600000, 0.3, 0.3), tiled=True,
                       compress="deflate", sparse_ok=True) as dst:
        dst.write(np.full((3, 256, 256), 120, np.uint8), window=((0, 256), (0, 256)))
    r = invoke("tile", forged, tmp_path / "ds", "--zooms", "2")
    assert r.exit_code == 2 and "declares 65000 x 65000 pixels" in r.output and "--force" in r.output
    assert not (tmp_path / "ds").exists()
    for args in (["tile", forged, tmp_path / "ds", "--zooms", "3-99999999999"],
                 ["pair", tmp_path, "--poses", forged, "--zooms", "3-99999999999"]):
        r = invoke(*args)
        assert r.exit_code == 2 and "past the deepest level there can be (30)" in r.output and len(r.output) < 400


def test_a_coarse_root_is_read_in_bounded_blocks_with_the_same_pixels(tmp_path, monkeypatch):
    """A root level far coarser than the mosaic reads the source in blocks under BLOCK_SOURCE_PIXELS; the
    tiles are the ones the unsplit read gives (rational and irrational scales)."""
    from gtauav_build.tiles import level_stream as levels
    from gtauav_build.tiles.grid import TileGrid
    from gtauav_build.tiles.source import open_mosaic

    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(600, 700, 5))
    with open_mosaic(src) as m:
        for extent in (700.0, 731.3):  # scale 700/128 = 5.47 (rational), and an irrational one
            grid = TileGrid(m.x0, m.y0, extent, extent, 64)

            def bands():
                return [(b.copy(), None if a is None else a.copy()) for b, a in levels.root_bands(m, grid, 1, 64)]

            whole = bands()
            monkeypatch.setattr(levels, "BLOCK_SOURCE_PIXELS", 3000)  # every band split in rows and columns
            split = bands()
            monkeypatch.undo()
            assert len(whole) == len(split)
            for (a, aa), (b, ba) in zip(whole, split):
                assert np.array_equal(a, b)
                ones = np.ones(a.shape[:2], np.float32)  # alpha None means every pixel valid
                assert np.array_equal(ones if aa is None else aa, ones if ba is None else ba)


POOL = """
import multiprocessing as mp, os, sys, time
from concurrent.futures import ProcessPoolExecutor
from gtauav_build.orphans import die_with_parent

def pid(_):
    time.sleep(0.2)
    return os.getpid()

if __name__ == "__main__":
    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn"), initializer=die_with_parent) as pool:
        print(" ".join(map(str, sorted(set(pool.map(pid, range(8)))))), flush=True)
        time.sleep(120)
"""


def test_pool_workers_die_with_a_killed_parent(tmp_path):
    """#24 item 14: kill -9 of a command with a process pool (localize, bench) leaves no worker behind."""
    import subprocess
    import sys
    import time

    script = tmp_path / "pool.py"
    script.write_text(POOL)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                              cwd=os.path.dirname(os.path.dirname(__file__)))
    workers = [int(p) for p in parent.stdout.readline().split()]
    assert workers
    parent.kill()
    parent.wait()

    def alive(pid):
        try:
            os.kill(pid, 0)
            with open(f"/proc/{pid}/stat") as fh:
                return fh.read().split()[2] != "Z"
        except (ProcessLookupError, FileNotFoundError):
            return False

    deadline = time.monotonic() + 10
    while any(alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(alive(p) for p in workers)


@pytest.mark.parametrize("edit, needle", [
    (lambda m: [], "the top level is [], but must be a JSON object"),
    (lambda m: {**m, "tiles": "oops"}, 'tiles is "oops", but must be a JSON object'),
    (lambda m: {**m, "pairing": "complete"}, 'pairing is "complete", but must be a JSON object'),
    (lambda m: {**m, "tiles": {**m["tiles"], "grid": {**m["tiles"]["grid"], "tile_size": "abc"}}},
     'tiles.grid.tile_size is "abc", but must be a whole number'),
    (lambda m: {**m, "pairing": {**m["pairing"], "arguments": None}}, "pairing.arguments is null"),
    (lambda m: {**m, "tiles": {k: v for k, v in m["tiles"].items() if k != "grid"}}, "tiles.grid is missing"),
])
def test_a_damaged_manifest_is_one_line_for_every_command(built, tmp_path, edit, needle):
    import json

    ds = tmp_path / "ds"
    shutil.copytree(built, ds, symlinks=True)
    (ds / "dataset.json").write_text(json.dumps(edit(json.loads((ds / "dataset.json").read_text()))))
    for args in (["validate", ds], ["pair", ds, "--poses", built.parent / "poses.csv", "--overwrite"],
                 ["eval", ds, "--out", tmp_path / "ev", "--backbone", "resnet18"]):
        r = invoke(*args)
        assert r.exit_code == 1 and needle in r.output and "Traceback" not in r.output, (args, r.output)


def test_checkpoints_embeddings_and_tables_that_lie_about_their_content(built, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq
    import torch

    from gtauav_build.dataset import Dataset
    from gtauav_build.errors import DatasetError
    from gtauav_build.evaluate.embeddings import load_embeddings
    from gtauav_build.learn.model import build_model, load_checkpoint

    good = build_model("resnet18", 32).config
    cases = {"not a dict": ("just text", "config: the top level is \"just text\", but must be a JSON object"),
             "no img_size": ({k: v for k, v in good.items() if k != "img_size"}, "config: img_size is missing"),
             "big": ({**good, "img_size": "big"}, 'config: img_size is "big", but must be a whole number'),
             "unknown": ({**good, "backbone": "no_such_net"}, "its config names backbone 'no_such_net'")}
    for name, (config, needle) in cases.items():
        torch.save({"config": config, "state_dict": {}}, tmp_path / f"{name}.pt")
        with pytest.raises(InputError, match=re.escape(needle)):
            load_checkpoint(tmp_path / f"{name}.pt")
    torch.save({"config": good, "state_dict": {"drone.fc.weight": torch.zeros(2)}}, tmp_path / "other.pt")
    with pytest.raises(InputError) as err:
        load_checkpoint(tmp_path / "other.pt")
    msg = str(err.value)
    assert "do not fit backbone resnet18 (Error(s) in loading state_dict" in msg and msg.endswith(" ...)")
    assert msg.count("\n") == 0
    # embeddings: complex, repeated ids, overflowing lengths, no dimension
    ids = np.array(["a", "b"])
    for name, arr in (("complex", np.ones((2, 3), np.complex64)), ("huge", np.full((2, 3), 1e38, np.float32)),
                      ("flat", np.ones((2, 0), np.float32))):
        (tmp_path / name).mkdir()
        np.save(tmp_path / name / "queries.npy", arr)
    with pytest.raises(InputError, match="holds complex64 values; give a real float array"):
        load_embeddings(tmp_path / "complex", "queries", ids)
    with pytest.raises(InputError, match="has length 1.73e\\+38, too large for float32"):
        load_embeddings(tmp_path / "huge", "queries", ids)
    with pytest.raises(InputError, match="0 dimensions"):
        load_embeddings(tmp_path / "flat", "queries", ids)
    (tmp_path / "dup").mkdir()
    pq.write_table(pa.table({"id": ["a", "b", "a"], "embedding": [[1.0], [2.0], [3.0]]}), tmp_path / "dup" / "queries.parquet")
    with pytest.raises(InputError, match="id 'a' appears more than once .rows 1 and 3."):
        load_embeddings(tmp_path / "dup", "queries", ids)
    (tmp_path / "holes").mkdir()
    pq.write_table(pa.table({"id": ["a", "b"], "embedding": [[1.0], None]}), tmp_path / "holes" / "queries.parquet")
    with pytest.raises(InputError, match="row 2 .b. has no embedding .null."):
        load_embeddings(tmp_path / "holes", "queries", ids)
    # a pairs table whose iou is text
    ds = tmp_path / "ds"
    shutil.copytree(built, ds, symlinks=True)
    pairs = pq.read_table(ds / "pairs.parquet")
    i = pairs.column_names.index("iou")
    pq.write_table(pairs.set_column(i, "iou", pa.array([str(v) for v in pairs.column("iou").to_pylist()])),
                   ds / "pairs.parquet")
    with pytest.raises(DatasetError, match="column iou holds string values, but must hold numbers"):
        Dataset(ds).read("pairs", ["iou"])


def test_device_and_pose_names_refused_at_the_door(built, tmp_path):
    import torch

    if not torch.cuda.is_available():
        r = invoke("eval", built, "--out", tmp_path / "ev", "--device", "cuda")
        assert r.exit_code == 2 and "sees no CUDA GPU" in r.output
    r = invoke("train", built, "--out", tmp_path / "run", "--device", "bogus")
    assert r.exit_code == 2 and "'bogus' is not a torch device" in r.output
    poses = tmp_path / "p.csv"
    row = ",1100,4900,60,0,-90,0,60,46.8,64,48\n"
    poses.write_text("image,x,y,alt,roll,pitch,yaw,hfov,vfov,width,height\n"
                     + "".join(n + row for n in (".", "sub/", "a\x00b.png", ".png", "ok.png")))
    ds = tmp_path / "ds"
    shutil.copytree(built, ds, symlinks=True)
    assert invoke("-q", "pair", ds, "--poses", poses, "--overwrite").exit_code == 0
    reasons = {r["image"]: r["reason"] for r in __import__("pyarrow.parquet").parquet.read_table(
        ds / "rejects.parquet").to_pylist()}
    assert "names no file" in reasons["."] and "names no file" in reasons["sub/"] and "names no file" in reasons[".png"]
    assert "control character" in reasons["a\x00b.png"] and "ok.png" not in reasons


def _refused(r, code, *needles):
    assert r.exit_code == code, r.output
    assert "Traceback" not in r.output and all(n in r.output for n in needles), r.output


def test_views_redrawn_from_another_pose_file_make_the_pairs_stale(built, tmp_path):
    """#37 item 7: `render` with poses_b after `pair` with poses redrew every paired view; eval scored them
    against the first flight's labels (R@1 0%) and validate said nothing."""
    ds = tmp_path / "ds"
    shutil.copytree(built, ds, symlinks=True)
    other = tmp_path / "poses_b.csv"
    write_poses(other, sample_poses((1000, 4744, 1256, 5000), 12, seed=3,
                                        ranges=PoseRanges(alt=(50, 80), width=64, height=48)))
    assert invoke("-q", "render", ds, "--mosaic", built.parent / "m.tif", "--poses", other).exit_code == 0
    for args in (["eval", ds, "--out", tmp_path / "ev", "--backbone", "resnet18", "--img-size", "32"],
                 ["train", ds, "--out", tmp_path / "run", "--backbone", "resnet18", "--img-size", "32"],
                 ["localize", ds, "--out", tmp_path / "loc", "--backbone", "resnet18", "--img-size", "32"]):
        _refused(invoke("-q", *args), 1, "its pairs are stale", "redrawn from other poses",
                 f"--poses {other} --overwrite")
    r = invoke("validate", ds)
    assert "rendered from another pose than their query's" in r.output
    assert invoke("-q", "pair", ds, "--poses", other, "--overwrite").exit_code == 0  # pairing the views' poses mends it
    assert not [f for f in validate(ds).errors if f.check == "files"]


def _sparse(path, side, dtype, count):
    import rasterio
    from rasterio.transform import from_origin

    with rasterio.open(path, "w", driver="GTiff", width=side, height=side, count=count, dtype=dtype,
                       crs="EPSG:32633", transform=from_origin(0, 6000, 0.05, 0.05), tiled=True,
                       compress="deflate", sparse_ok=True) as dst:
        dst.write(np.ones((count, 256, 256), dtype), window=((0, 256), (0, 256)))
    return path


def test_forged_sparse_rasters_are_refused_by_every_reader(built, tmp_path):
    """#37 item 8: a sparse GeoTIFF declaring 30 GB as render --mosaic, or 25 GB as pair --dem or --dsm, hung in
    the downsampled read; tile already refused such a file."""
    mosaic = _sparse(tmp_path / "mosaic.tif", 100_000, "uint8", 3)
    dem = _sparse(tmp_path / "dem.tif", 80_000, "float32", 1)
    ds = tmp_path / "ds"
    shutil.copytree(built, ds, symlinks=True)
    poses = built.parent / "poses.csv"
    _refused(invoke("-q", "render", ds, "--mosaic", mosaic, "--poses", poses, "--overwrite"), 2,
             f"{mosaic}: this mosaic's header declares 100000 x 100000 pixels", "forged, or mostly empty")
    for args in (["pair", ds, "--poses", poses, "--dem", dem, "--overwrite"],
                 ["render", ds, "--mosaic", built.parent / "m.tif", "--poses", poses, "--dsm", dem]):
        _refused(invoke("-q", *args), 2, f"{dem}: this elevation model's header declares 80000 x 80000")


def test_a_dem_without_heights_is_refused_before_any_work(built, tmp_path):
    """#37 item 9: localize --dem on an all-NaN DEM fell back to the homography for every query without a word,
    and pair blamed the DEM's coverage."""
    import rasterio
    from rasterio.transform import from_origin

    dem = tmp_path / "nan.tif"
    with rasterio.open(dem, "w", driver="GTiff", width=64, height=64, count=1, dtype="float32", crs="EPSG:32633",
                       transform=from_origin(900, 5100, 8.0, 8.0)) as dst:
        dst.write(np.full((1, 64, 64), np.nan, np.float32))
    ds = tmp_path / "ds"
    shutil.copytree(built, ds, symlinks=True)
    _refused(invoke("-q", "pair", ds, "--poses", built.parent / "poses.csv", "--dem", dem, "--overwrite"), 1,
             f"{dem}: has no heights over the area needed")
    _refused(invoke("-q", "localize", built, "--out", tmp_path / "loc", "--backbone", "resnet18", "--img-size", "32",
                    "--dem", dem), 1, f"{dem}: has no heights over the area needed")
    assert not (tmp_path / "loc" / "metrics.json").exists()


def test_a_report_is_read_back_only_against_its_own_dataset(built, tmp_path):
    """#37 item 10: `poses refine` took another dataset's localize report (same image names, other poses)."""
    ds = tmp_path / "ds"
    shutil.copytree(built, ds, symlinks=True)
    report = tmp_path / "loc"
    r = invoke("-q", "localize", ds, "--out", report, "--backbone", "resnet18", "--img-size", "32", "--matcher", "sift",
               "--top-k", "3")
    assert r.exit_code in (0, 1) and (report / "metrics.json").exists(), r.output
    assert invoke("-q", "poses", "refine", ds, "--localized", report, "--out", tmp_path / "ok.csv").exit_code == 0
    other = tmp_path / "other"  # the same world and image names, paired with other poses
    shutil.copytree(built, other, symlinks=True)
    poses_b = tmp_path / "poses_b.csv"
    write_poses(poses_b, sample_poses((1000, 4744, 1256, 5000), 12, seed=4,
                                          ranges=PoseRanges(alt=(50, 80), width=64, height=48)))
    assert invoke("-q", "render", other, "--mosaic", built.parent / "m.tif", "--poses", poses_b).exit_code == 0
    assert invoke("-q", "pair", other, "--poses", poses_b, "--overwrite").exit_code == 0
    _refused(invoke("-q", "poses", "refine", other, "--localized", report, "--out", tmp_path / "bad.csv"), 1,
             f"{report}: a localize report on {ds}", f"not on {other}")
    assert not (tmp_path / "bad.csv").exists()
    _refused(invoke("-q", "validate", other, "--localized", report), 1, "a localize report on")


def test_weights_files_that_would_break_the_model_are_refused_when_loaded(tmp_path):
    """#37 item 11: a 7 x 7 logit_scale, a NaN conv weight, a file of which only BatchNorm's counters fit."""
    import timm
    import torch

    from gtauav_build.learn.model import build_model

    state = timm.create_model("mobilenetv3_small_100", pretrained=False).state_dict()
    conv = next(k for k, v in state.items() if v.dim() == 4)
    cases = {
        "scale.pth": ({**{f"model.{k}": v for k, v in state.items()}, "logit_scale": torch.ones(7, 7)},
                      "its logit_scale is a 7 x 7 tensor, not one number"),
        "nan.pth": ({**state, conv: torch.full_like(state[conv], float("nan"))},
                    f"tensor {conv} holds NaN or infinite values"),
        "counters.pth": ({k: v for k, v in state.items() if k.endswith("num_batches_tracked")}, "fits timm's"),
    }
    for name, (sd, needle) in cases.items():
        torch.save(sd, tmp_path / name)
        with pytest.raises(InputError, match=re.escape(needle)):
            build_model("mobilenetv3_small_100", 32, weights=tmp_path / name)
    torch.save(state, tmp_path / "good.pth")  # the same file, whole, loads
    assert build_model("mobilenetv3_small_100", 32, weights=tmp_path / "good.pth").config["init"]["kind"] == "file"


def test_export_never_writes_over_its_input_or_a_runs_checkpoints(tmp_path):
    """#37 item 12: `export checkpoint RUN/best.pt --out RUN/best.pt --overwrite` destroyed its own input."""
    from gtauav_build.learn.model import build_model, save_checkpoint

    run = tmp_path / "run"
    run.mkdir()
    (run / "log.jsonl").write_text('{"epoch": 1}\n')
    model = build_model("mobilenetv3_small_100", 32)
    save_checkpoint(run / "best.pt", model, {})
    save_checkpoint(run / "last.pt", model, {})
    before = (run / "best.pt").read_bytes(), (run / "last.pt").read_bytes()
    link = tmp_path / "same.pt"
    link.symlink_to(run / "best.pt")
    for out, needle in ((run / "best.pt", "that is the checkpoint being exported"),
                        (link, "that is the checkpoint being exported"),
                        (run / "last.pt", "that is a training run's own checkpoint")):
        _refused(invoke("export", "checkpoint", run / "best.pt", "--out", out, "--overwrite"), 2, needle)
    assert ((run / "best.pt").read_bytes(), (run / "last.pt").read_bytes()) == before
    assert invoke("-q", "export", "checkpoint", run / "best.pt", "--out", tmp_path / "release.pth").exit_code == 0


def test_dask_scheduler_files_that_are_missing_or_not_ones(built, tmp_path):
    """#37 item 13: a missing scheduler file hung (distributed waits for it to appear); garbage gave an
    AssertionError traceback."""
    import json
    import time

    missing = tmp_path / "nowhere.json"
    t0 = time.monotonic()
    _refused(invoke("eval", built, "--out", tmp_path / "ev", "--backbone", "resnet18", "--img-size", "32",
                    "--dask-scheduler-file", missing), 2, f"--dask-scheduler-file {missing}: no such file")
    assert time.monotonic() - t0 < 20
    for text, needle in (("\x00\x01garbage", "not JSON"), (json.dumps({"type": "Scheduler"}), "holds no scheduler address"),
                         (json.dumps([1, 2]), "holds no scheduler address")):
        (tmp_path / "s.json").write_text(text)
        _refused(invoke("eval", built, "--out", tmp_path / "ev", "--backbone", "resnet18", "--img-size", "32",
                        "--dask-scheduler-file", tmp_path / "s.json"), 2, needle)


def test_messages_name_what_is_wrong(tmp_path, recwarn):
    """#37 item 14: the recipe's hub without --pretrained, Pillow's raw warnings on a 169 Mpx photo, and a
    geographic CRS tag on a raster in metres."""
    from gtauav_build.interop.photos import read_photo
    from gtauav_build.learn.model import check_init
    from gtauav_build.learn.recipes import apply_recipe

    opts, lines = apply_recipe("game4loc-cross", {"pretrained": False, "hub": False}, {"pretrained"})
    assert opts["pretrained"] is False and opts["hub"] is False and any("hub = False" in line for line in lines)
    check_init(opts["backbone"], opts["pretrained"], None, opts["hub"])  # no "--hub goes with --pretrained"
    big = forged_png(tmp_path / "big.png", 13000, 13000)  # 169 Mpx: Pillow warns, under its own error limit
    with pytest.raises(InputError, match="13000 x 13000 pixels .169 Mpx. would decode to more than"):
        read_photo(big)
    assert not [w for w in recwarn if "DecompressionBomb" in type(w.message).__name__]
    metres = write_geotiff(tmp_path / "tagged.tif", smooth_rgb(64, 64, 1), x0=500000.0, y0=4500000.0, crs="EPSG:4326")
    for extra in ([], ["--warp"]):
        _refused(invoke("tile", metres, tmp_path / f"ds{len(extra)}", "--zooms", "1", *extra), 1,
                 "cannot be degrees (latitudes past 90): the CRS tag is wrong", "gdal_edit.py -a_srs")


def test_pose_files_are_written_in_the_format_their_name_says(built, tmp_path):
    """#37 item 15: `synth poses --out P.parquet` wrote CSV text into it, which pair then refused as corrupt."""
    from gtauav_build.pairing.poses import load_poses

    for name in ("p.parquet", "p.jsonl", "p.csv"):
        assert invoke("-q", "synth", "poses", "--mosaic", built.parent / "m.tif", "--out", tmp_path / name,
                      "--n", "4", "--seed", "1").exit_code == 0
    rows = [load_poses(tmp_path / n) for n in ("p.parquet", "p.jsonl", "p.csv")]
    assert all(len(p) == 4 and p.ok.all() for p in rows)
    assert all(np.array_equal(rows[0].x, p.x) and list(rows[0].image) == list(p.image) for p in rows)
    assert (tmp_path / "p.parquet").read_bytes()[:4] == b"PAR1"
    _refused(invoke("synth", "poses", "--mosaic", built.parent / "m.tif", "--out", tmp_path / "p.txt", "--n", "4"), 2,
             "name it .csv, .parquet or .jsonl")
    assert not (tmp_path / "p.txt").exists()
