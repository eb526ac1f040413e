"""Tiling in stripes of bands, one task each: the streaming tiler's tiles, byte for byte, on any executor.

The streaming tiler (level_stream.py) reads each chain's root level in bands of B
rows, and level k of the chain gets band j's rows by halving band j k times.
So band j of every level is a pure function of j, and of nothing computed
before it. Here a chain's bands are cut into stripes (ranges of band
indices). A stripe task computes its bands and cuts the tiles whose first row
lies in the stripe, reading the bands after it as a halo where a tile runs
past its end (offset grids, and tiles taller than the stripe).

Coarse levels are done in later phases: where a stripe would hold only a few
rows of a level, the phase stops, and each of its stripes writes its bands at
that level losslessly (.npz, with which bands had an alpha). The next phase
reads its bands from those files instead of the mosaic, in taller stripes.
Every band passes through exactly the arithmetic the streaming tiler applies.

A finished stripe leaves a marker (its tiles' rows) in DATASET/.tiling/: a
rerun skips it without listing any tile, and the tiles table is put together
from the markers, in the order the streaming tiler emits its rows.
"""

from __future__ import annotations

import os
import time
import uuid
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..log import get_logger, progress_enabled
from ..tables.atomic import atomic_path, remove_stale_temporaries
from .grid import TileGrid, tile_name
from .level_stream import LevelBuffer, chain_band_rows, plan_chains, root_band
from .resample import halve
from .source import Mosaic, MosaicSpec

log = get_logger("tile")
WORK_DIR = ".tiling"  # in the dataset: markers and intermediate levels, removed when the tiles are committed
STRIPE_PIXELS = 1 << 23  # level pixels a stripe reads at its phase's first level: about a second of work
MIN_STRIPE_TILE_ROWS = 4  # a phase stops before a level where its stripes would hold fewer tile rows
# a stripe holds at least this many tile rows of its phase's first level: the halo an offset grid needs (the
# next band, computed whole) then adds at most 1/8 to what it reads (with stripes of one band it was 1/1)
FIRST_LEVEL_TILE_ROWS = 8
ROW_FIELDS = ("band", "level", "zoom", "offset", "x", "y", "frac")  # a marker's arrays; the first two order rows


@dataclass(frozen=True)
class Phase:
    """Levels ``chain[first:stop]`` of one chain, cut in stripes of ``stripe_bands`` bands of ``band_rows`` root
    rows; a phase with ``first`` > 0 reads its bands from the previous phase's files of level ``chain[first]``."""

    chain_index: int
    chain: tuple[int, ...]
    first: int
    stop: int
    band_rows: int
    stripe_bands: int
    bands: int
    previous_stripe_bands: int = 0

    def level_rows(self, k: int) -> int:
        """Rows of chain level ``k`` in one full band."""
        return self.band_rows >> k

    def stripes(self) -> list[tuple[int, int]]:
        """The phase's stripes: [a, b) band ranges."""
        s = self.stripe_bands
        return [(a, min(a + s, self.bands)) for a in range(0, self.bands, s)]


@dataclass(frozen=True)
class StripeTask:
    """One stripe of one phase: what a worker needs to cut it (all picklable)."""

    mosaic: MosaicSpec
    grid: TileGrid
    phase: Phase
    bands: tuple[int, int]
    zooms: tuple[int, ...]
    offsets: tuple[int, ...]
    encode: object  # (path, rgb, alpha) -> None, with the run's format settings (pyramid.TileEncoder)
    dataset: str

    @property
    def name(self) -> str:
        """The stripe's marker name: chain, phase's first level, band range."""
        return f"c{self.phase.chain_index}-l{self.phase.first}-b{self.bands[0]}-{self.bands[1]}"

    def marker(self) -> Path:
        """Its done marker."""
        return Path(self.dataset) / WORK_DIR / f"{self.name}.done.npz"

    def label(self) -> str:
        """How an error names it."""
        return f"tiling stripe {self.name} (bands {self.bands[0]}-{self.bands[1] - 1})"


def plan_phases(grid: TileGrid, mosaic: Mosaic, zooms: list[int]) -> list[Phase]:
    """Every chain's phases: stripes of about STRIPE_PIXELS and at least FIRST_LEVEL_TILE_ROWS tile rows, a
    phase ending before a level where its stripes would hold fewer than MIN_STRIPE_TILE_ROWS tile rows.
    Depends only on the mosaic's size and the levels (a rerun finds the same stripes, whatever executor it
    runs on).

    Args:
        grid: the tile grid.
        mosaic: the source.
        zooms: the levels to cut.

    Returns:
        The phases, by chain, first phase first.
    """
    phases = []
    for index, chain in enumerate(plan_chains(grid, mosaic, zooms)):
        band_rows = chain_band_rows(grid.tile_size, len(chain))
        bands = -(-grid.level_shape(chain[0])[0] // band_rows)
        first, previous = 0, 0
        while first < len(chain):
            cols = grid.level_shape(chain[first])[1]
            rows = band_rows >> first
            least = -(-FIRST_LEVEL_TILE_ROWS * grid.tile_size // rows)
            size = min(bands, max(least, round(STRIPE_PIXELS / (rows * cols))))
            stop = first + 1
            if size >= bands:
                stop = len(chain)  # one stripe holds the whole chain: no intermediate level
            while stop < len(chain) and size * (band_rows >> stop) >= MIN_STRIPE_TILE_ROWS * grid.tile_size:
                stop += 1
            phases.append(Phase(index, tuple(chain), first, stop, band_rows, size, bands, previous))
            first, previous = stop, size
    return phases


def stripe_tasks(phase: Phase, mosaic: MosaicSpec, grid: TileGrid, zooms, offsets, encode,
                 dataset: Path) -> list[StripeTask]:
    """The StripeTasks of a phase.

    Args:
        phase: the Phase.
        mosaic: how workers open the mosaic.
        grid: the tile grid.
        zooms: the levels to cut (the chain's others only pass through).
        offsets: the grid offsets.
        encode: the TileEncoder.
        dataset: the dataset directory.

    Returns:
        One task per stripe, first band first.
    """
    return [StripeTask(mosaic, grid, phase, ab, tuple(sorted(set(zooms))), tuple(sorted(set(offsets))), encode,
                       str(dataset)) for ab in phase.stripes()]


def _intermediate(dataset: str, phase: Phase, level: int, bands: tuple[int, int]) -> Path:
    return Path(dataset) / WORK_DIR / f"c{phase.chain_index}-l{level}-b{bands[0]}-{bands[1]}.level.npz"


class _Bands:
    """Band j of a phase's first level: resampled from the mosaic, or read from the previous phase's files.

    The mosaic is opened for the stripe and closed after it (a stripe is seconds of work, opening a GeoTIFF a
    millisecond): an open Mosaic holds its rasterio.Env entered on its thread, and one kept open between tasks
    would interleave with the Envs other code on that thread enters and leaves.
    """

    def __init__(self, task: StripeTask):
        self.task, self.phase = task, task.phase
        self.file_start, self.file = None, {}  # the previous phase's stripe file now open, and where it starts
        self.mosaic = None

    def __enter__(self) -> "_Bands":
        return self

    def __exit__(self, *exc) -> None:
        if self.mosaic is not None:
            self.mosaic.close()

    def __call__(self, j: int) -> tuple:
        p = self.phase
        if p.first == 0:
            if self.mosaic is None:
                self.mosaic = self.task.mosaic.open()
            return root_band(self.mosaic, self.task.grid, p.chain[0], p.band_rows, j)
        s = p.previous_stripe_bands
        a = j // s * s
        if a != self.file_start:
            path = _intermediate(self.task.dataset, p, p.first, (a, min(a + s, p.bands)))
            with np.load(path, allow_pickle=False) as f:  # plain arrays only: nothing in it can run code
                self.file_start, self.file = a, {k: f[k] for k in f.files}
        f = self.file
        start = int(f["band_rows"][: j - a].sum())
        rgb = f["rgb"][start: start + f["band_rows"][j - a]]
        alpha = f["alpha"][start: start + len(rgb)] if f["has_alpha"][j - a] else None
        return rgb, alpha


def run_stripe(task: StripeTask) -> dict:
    """Cut one stripe's tiles into DATASET/satellite/ (each renamed into place), write its next level's bands if
    a later phase needs them, then its marker.

    Args:
        task: the StripeTask.

    Returns:
        What it did: tiles covered (empty ones too), bands read (its own and the halo's), bands owned, bytes
        written (tiles and the next level's bands), bytes read (the mosaic or the previous level's bands), seconds.
    """
    t0, read0 = time.perf_counter(), _bytes_read()
    p, (a, b) = task.phase, task.bands
    # one file per attempt: a stripe begun again (its worker lost, or the run stopped) shows as two; counted below
    (Path(task.dataset) / WORK_DIR / f"{task.name}.attempt-{uuid.uuid4().hex[:12]}").touch()
    rows: list[tuple] = []
    band, written = [a], [0]

    def sink(zoom, offset, x, y, rgb, alpha):
        frac = 1.0 if alpha is None else float(alpha.mean())
        rows.append((band[0], zoom, offset, x, y, frac))
        if frac > 0.0 and frac >= task.encode.min_valid:
            written[0] += task.encode(Path(task.dataset) / task.encode.folder /
                                      tile_name(zoom, offset, x, y, task.encode.ext), rgb, alpha)

    buffers = []
    for k in range(p.first, p.stop):
        n = p.level_rows(k)
        r1 = b * n if b < p.bands else 1 << 62
        buffers.append(LevelBuffer(p.chain[k], task.grid, list(task.offsets),
                                   sink if p.chain[k] in task.zooms else None, row_range=(a * n, r1)))
    carried, read = [], 0
    with _Bands(task) as source:
        for j in range(a, p.bands):
            if j >= b and all(buf.done for buf in buffers):
                break
            band[0], read = j, read + 1
            rgb, alpha = source(j)
            for i, buf in enumerate(buffers):
                if i:
                    rgb, alpha = halve(rgb, alpha)
                buf.push(rgb, alpha)
            if p.stop < len(p.chain) and j < b:
                carried.append(halve(rgb, alpha))
    if carried:
        written[0] += _write_level(_intermediate(task.dataset, p, p.stop, (a, b)), carried)
    _write_marker(task, rows)
    return {"tiles": len(rows), "bands_read": read, "bands_owned": b - a, "bytes_written": written[0],
            "bytes_read": _bytes_read() - read0, "seconds": time.perf_counter() - t0}


def _bytes_read() -> int:
    """Bytes this thread has read through system calls so far (Linux; 0 elsewhere): what a stripe reads."""
    try:
        with open("/proc/thread-self/io") as fh:
            return next(int(line.split()[1]) for line in fh if line.startswith("rchar:"))
    except (OSError, StopIteration):
        return 0


def _write_level(path: Path, bands: list[tuple]) -> int:
    """A stripe's bands of the next phase's first level: exact pixels and which bands had an alpha."""
    has_alpha = np.array([al is not None for _, al in bands])
    rgb = np.concatenate([c for c, _ in bands])
    alpha = (np.concatenate([al if al is not None else np.ones(c.shape[:2], np.float32) for c, al in bands])
             if has_alpha.any() else np.zeros((0,), np.float32))
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, rgb=rgb, alpha=alpha, has_alpha=has_alpha, band_rows=np.array([len(c) for c, _ in bands]))
    return path.stat().st_size


def _write_marker(task: StripeTask, rows: list[tuple]) -> None:
    """The stripe's marker: the rows of every tile it cut (empty ones too, for the counts)."""
    level = {z: k for k, z in enumerate(task.phase.chain)}
    cols = list(zip(*rows)) if rows else [[]] * 6
    arrays = {
        "band": np.array(cols[0], np.int64),
        "level": np.array([level[z] for z in cols[1]], np.int16),
        "zoom": np.array(cols[1], np.int16),
        "offset": np.array(cols[2], np.int16),
        "x": np.array(cols[3], np.int32),
        "y": np.array(cols[4], np.int32),
        "frac": np.array(cols[5], np.float64),
    }
    with atomic_path(task.marker()) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, chain=np.int16(task.phase.chain_index), **arrays)


def read_markers(paths: list[Path], kept: set[str] = frozenset()) -> dict[str, np.ndarray]:
    """Every marker's rows, in the streaming tiler's order: by chain, band, level, offset, row, column.

    Args:
        paths: the markers.
        kept: those (as str) left by an earlier run.

    Returns:
        Arrays ``chain``, ROW_FIELDS and ``kept`` (the row came from a marker in ``kept``), sorted.
    """
    parts = []
    for path in paths:
        with np.load(path, allow_pickle=False) as f:
            part = {k: f[k] for k in ROW_FIELDS}
            part["chain"] = np.full(len(part["band"]), int(f["chain"]), np.int16)
            part["kept"] = np.full(len(part["band"]), str(path) in kept)
            parts.append(part)
    rows = {k: np.concatenate([p[k] for p in parts]) for k in ("chain", "kept", *ROW_FIELDS)}
    order = np.lexsort((rows["x"], rows["y"], rows["offset"], rows["level"], rows["band"], rows["chain"]))
    return {k: v[order] for k, v in rows.items()}


def remove_work(dataset: Path) -> None:
    """Delete DATASET/.tiling once the tiles table that its markers fed is committed."""
    work = Path(dataset) / WORK_DIR
    if work.is_dir():
        for entry in os.scandir(work):
            os.unlink(entry.path)
        work.rmdir()


def cut_in_stripes(executor, spec: MosaicSpec, mosaic: Mosaic, grid: TileGrid, zooms: list[int],
                   offsets: list[int], encode, dataset: Path) -> tuple[list, dict, dict]:
    """Cut the pyramid stripe by stripe on ``executor``, phase after phase; stripes with a marker are skipped.

    Args:
        executor: a cluster/executor.py Executor.
        spec: how workers open the mosaic.
        mosaic: the same mosaic, open here (for its size).
        grid: the tile grid.
        zooms: the levels.
        offsets: the grid offsets.
        encode: the TileEncoder.
        dataset: the dataset directory.

    Returns:
        (rows (zoom, offset, x, y, path, valid fraction) in the streaming tiler's order, tiles per level,
        counts written / reused / empty / low / stripes run / stripes kept).

    Raises:
        TaskFailed: a stripe failed; its marker is not written and nothing is committed.
    """
    work = Path(dataset) / WORK_DIR
    work.mkdir(exist_ok=True)
    remove_stale_temporaries(work)
    phases = plan_phases(grid, mosaic, zooms)
    rank = {p: sum(q.chain_index == p.chain_index and q.first < p.first for q in phases) for p in phases}
    tasks = [[t for p in phases if rank[p] == r for t in stripe_tasks(p, spec, grid, zooms, offsets, encode, dataset)]
             for r in range(max(rank.values()) + 1)]
    kept = {t.name for ts in tasks for t in ts if t.marker().exists()}
    total = sum(len(ts) for ts in tasks)
    work_done: Counter = Counter()  # summed over the stripes run: what benchmarks/bench_scale_out.py models
    with tqdm(total=total, initial=len(kept), unit="stripe", desc="tiling", disable=not progress_enabled(),
              leave=False) as bar:
        for batch in tasks:  # a phase reads the files the phase before it wrote
            todo = [t for t in batch if t.name not in kept]
            t0 = time.perf_counter()
            for _, did in executor.imap(run_stripe, todo, label=StripeTask.label):
                work_done.update(did)
                bar.update(1)
            work_done["wall_in_phases"] += time.perf_counter() - t0
    # a worker killed mid-write leaves a temporary; every worker is done now, and this process holds the lock
    remove_stale_temporaries(Path(dataset) / encode.folder)
    attempts = Counter(e.name.split(".attempt-")[0] for e in os.scandir(work) if ".attempt-" in e.name)
    rerun = sum(max(0, n - 1) for name, n in attempts.items() if name not in kept)
    if rerun:
        log.warning(f"{rerun} stripe(s) were begun again (a worker lost, or an earlier run stopped mid-stripe); "
                    "no tile changed")
    rows = read_markers([t.marker() for ts in tasks for t in ts], {str(t.marker()) for ts in tasks for t in ts
                                                                     if t.name in kept})
    written = (rows["frac"] > 0) & (rows["frac"] >= encode.min_valid)
    table = [(int(z), int(o), int(x), int(y), f"{encode.folder}/{tile_name(int(z), int(o), int(x), int(y), encode.ext)}",
              float(f)) for z, o, x, y, f in zip(rows["zoom"][written], rows["offset"][written], rows["x"][written],
                                                  rows["y"][written], rows["frac"][written])]
    per_zoom = {z: int(np.sum(rows["zoom"][written] == z)) for z in sorted(set(zooms))}
    counts = {"written": int(np.sum(written & ~rows["kept"])), "reused": int(np.sum(written & rows["kept"])),
              "empty": int(np.sum(rows["frac"] <= 0)), "low": int(np.sum((rows["frac"] > 0) & ~written)),
              "stripes_run": total - len(kept), "stripes_kept": len(kept), "stripes_rerun": rerun,
              "work": dict(work_done)}
    return table, per_zoom, counts
