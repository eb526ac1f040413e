"""Shared fixtures: tiny seeded mosaics written in tmp_path."""

from __future__ import annotations

import gc
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner


@pytest.fixture(autouse=True)
def _long_lived_objects_frozen():
    """What the suite's process holds when a test starts (torch, timm, dask, earlier fixtures: half a million
    objects) is left out of the garbage collections the test makes. Each gc.collect() walks every tracked object,
    and this process holds far more than a command's: give_back_freed()'s collection after each pairing block
    took 0.16-0.4 s here (47 of the 114 s four modules ran; 1.1 s frozen). Collected first, so the last test's
    garbage is not kept; what a test makes is collected as usual."""
    gc.collect()
    gc.freeze()
    yield


def invoke(*args):
    """Run the gtauav CLI in-process; arguments may be paths or numbers. A command that succeeds must have
    kept stdout for its results (check_stdout)."""
    from gtauav_build.cli.main import cli

    result = CliRunner().invoke(cli, [str(a) for a in args])
    if result.exit_code == 0:
        check_stdout([str(a) for a in args], result)
    return result


# commands whose result is a table or a text, not the paths of what they wrote
TEXT_RESULTS = {"demo", "validate", "bench ablation", "export checkpoint"}


def command_of(args: list[str]) -> str:
    """The command an argument list runs ("tile", "show map"), options before it left out."""
    from gtauav_build.cli.main import cli

    words, group = [], cli
    for a in args:
        if a.startswith("-"):
            continue
        sub = getattr(group, "commands", {}).get(a)
        if sub is None:
            break
        words.append(a)
        group = sub
    return " ".join(words)


def check_stdout(args: list[str], result) -> None:
    """stdout carries only results (the README's promise): the paths the command wrote, each on a line of its
    own and existing, or (TEXT_RESULTS) its result text; log lines and progress go to stderr."""
    if {"--help", "-h", "--version"} & set(args):
        return
    command = command_of(args)
    lines = [line for line in result.stdout.splitlines() if line.strip()]
    assert lines, f"gtauav {command}: printed no result on stdout"
    logged = {line.strip() for line in result.stderr.splitlines() if line.strip()}
    assert not logged & {line.strip() for line in lines}, f"gtauav {command}: a log line went to stdout"
    if command not in TEXT_RESULTS:
        for line in lines:
            assert Path(line).exists(), f"gtauav {command}: stdout line {line!r} is not the path of a result"


def write_geotiff(path: Path, rgb: np.ndarray, x0=1000.0, y0=5000.0, res=(1.0, 1.0), crs="EPSG:32633",
                  nodata=None, alpha=None) -> Path:
    import rasterio
    from rasterio.transform import from_origin

    h, w = rgb.shape[:2]
    bands = [rgb[..., i] for i in range(3)]
    if alpha is not None:
        bands.append(alpha)
    profile = dict(driver="GTiff", width=w, height=h, count=len(bands), dtype="uint8",
                   transform=from_origin(x0, y0, res[0], res[1]))
    if crs:
        profile["crs"] = crs
    if nodata is not None:
        profile["nodata"] = nodata
    if alpha is not None:
        profile["photometric"] = "RGB"
        profile["alpha"] = "YES"
    with rasterio.open(path, "w", **profile) as dst:
        for i, band in enumerate(bands, 1):
            dst.write(band, i)
    return path


def smooth_rgb(h: int, w: int, seed: int = 0) -> np.ndarray:
    """Random but spatially varied content (so misplaced pixels show up)."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(h, w, 3)).astype(np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    grad = np.stack([xx * 200.0 / w, yy * 200.0 / h, (xx + yy) * 100.0 / (w + h)], -1)
    return np.clip(0.5 * base + grad * 0.5, 0, 255).astype(np.uint8)


@pytest.fixture
def make_mosaic(tmp_path):
    def make(h=512, w=512, seed=0, name="mosaic.tif", **kw):
        return write_geotiff(tmp_path / name, smooth_rgb(h, w, seed), **kw)

    return make


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """A rendered, paired 1024 px world with 160 poses (train tests, ablation)."""
    from gtauav_build.synth.mosaic import write_mosaic
    from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses

    tmp = tmp_path_factory.mktemp("train")
    world = write_mosaic(tmp / "world.tif", size=1024, gsd=0.5, seed=3)
    ds = tmp / "ds"
    assert invoke("-q", "tile", world, ds, "--zooms", "2-3", "--tile-size", "128", "--offset", "0", "--offset", "64").exit_code == 0
    poses = tmp / "poses.csv"
    write_poses(poses, sample_poses((500000, 4499488, 500512, 4500000), 160, seed=1,
                                        ranges=PoseRanges(alt=(45, 110), width=96, height=72)))
    assert invoke("-q", "render", ds, "--mosaic", world, "--poses", poses).exit_code == 0
    assert invoke("-q", "pair", ds, "--poses", poses).exit_code == 0
    return ds
