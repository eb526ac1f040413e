"""Shared click options and value parsers with validating callbacks."""

from __future__ import annotations

import contextlib
import errno
import math
from pathlib import Path

import click

from ..learn import MAX_IMG_SIZE
from ..tables.labels import Thresholds

MAX_ZOOM = 30  # 2^30 tiles across: finer than a millimetre on the whole Earth


def parse_int_list(text: str, what: str, maximum: int | None = None) -> list[int]:
    """'4-7' -> [4, 5, 6, 7]; '2,4,6' -> [2, 4, 6]; '3' -> [3] (non-negative, at most ``maximum``).
    Raises click.BadParameter."""
    out: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        lo, _, hi = part.partition("-")
        try:
            lo_i = int(lo)
            hi_i = int(hi) if hi else lo_i
        except ValueError:
            raise click.BadParameter(f"{part!r} is not a whole number or a range like 4-7") from None
        if hi_i < lo_i:
            raise click.BadParameter(f"{what} range {part!r} is empty (high end below low end)")
        if maximum is not None and hi_i > maximum:
            raise click.BadParameter(f"{what} {hi_i} in {part!r} is past the deepest level there can be ({maximum})")
        out.extend(range(lo_i, hi_i + 1))
    if not out:
        raise click.BadParameter(f"{what} {text!r} selects nothing; give e.g. 4-7 or 2,3")
    return sorted(set(out))


def parse_name_list(text: str | None) -> list[str] | None:
    """'03, 08' -> ['03', '08']; None or empty -> None."""
    names = [t.strip() for t in text.split(",") if t.strip()] if text else []
    return names or None


class Finite(click.FloatRange):
    """A float range that also refuses NaN and infinities (click's FloatRange lets NaN through: every
    comparison with it is false)."""

    name = "finite float"

    def convert(self, value, param, ctx):
        """The value as a finite float in the range, else a one-line error naming the option."""
        rv = super().convert(value, param, ctx)
        if not math.isfinite(rv):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return rv


def zooms_callback(ctx, param, value):
    """click callback: --zooms '4-7' or '2,3' as a sorted list of levels."""
    if value is None:
        return None
    return parse_int_list(value, "zoom", MAX_ZOOM)


def device_callback(ctx, param, value):
    """click callback: --device as torch spells it, and present on this machine (a one-line error otherwise)."""
    if value is None:
        return None
    import torch

    try:
        dev = torch.device(value)
    except (RuntimeError, ValueError):
        raise click.BadParameter(f"{value!r} is not a torch device; give e.g. cpu, cuda or cuda:1") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise click.BadParameter(f"{value!r}: this machine's torch sees no CUDA GPU; leave --device out to use "
                                 "the CPU")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise click.BadParameter(f"{value!r}: this machine has {torch.cuda.device_count()} CUDA GPU(s), "
                                 f"numbered from 0")
    if dev.type not in ("cpu", "cuda") and not (dev.type == "mps" and torch.backends.mps.is_available()):
        raise click.BadParameter(f"{value!r}: gtauav runs on cpu or cuda (or mps where available)")
    return value


def precision_choice(help_text: str):
    """--precision, one choice list and default (learn/step.py resolve_precision reads them); ``help_text``: what
    the command autocasts."""
    return click.option("--precision", type=click.Choice(["auto", "fp32", "bf16", "fp16"]), default="auto",
                        show_default=True, help=help_text)


def precision_option(f):
    """--precision of the embedding (eval, localize, index, locate)."""
    return precision_choice("Autocast precision of the embedding (normalised in fp32); auto: bf16 on GPUs that "
                            "have it (fp16 on others), fp32 on the CPU.")(f)


def _matcher_callback(ctx, param, value):
    from ..errors import UsageError
    from ..matching.registry import spec_of

    try:
        spec_of(value)
    except UsageError as exc:
        raise click.BadParameter(str(exc).removeprefix("--matcher ")) from None
    return value


def matcher_options(default: str):
    """--matcher (a name of matching/features.py's registry), --ground-warp and --second-pass: how localize, locate
    and the benchmarks match a view against a tile (docs/localization.md)."""
    from ..matching.registry import CASCADES, MATCHERS, names, spec_of

    def decorate(f):
        f = click.option("--second-pass/--no-second-pass", default=True, show_default=True,
                         help="Warp the view by its first match into the tile's frame and match again (kept when it "
                              "gains inliers).")(f)
        f = click.option("--ground-warp/--no-ground-warp", default=True, show_default=True,
                         help="Warp a view whose pose gives attitude and height onto the ground at the tile's "
                              "resolution, north up, before matching.")(f)
        listed = "; ".join(f"{s.name}: {s.summary}" + (f" (the '{s.extra}' extra)" if s.extra else "")
                           for s in [*map(spec_of, CASCADES), *MATCHERS.values()])
        return click.option("--matcher", default=default, show_default=True, callback=_matcher_callback,
                            metavar="|".join(names()), help=f"Local features and their matcher. {listed}.")(f)
    return decorate


def pos_option(help_text: str = "IoU above this: positive pair."):
    """--pos, the positive threshold, with the label rule's default (tables/labels.py Thresholds)."""
    return click.option("--pos", type=Finite(0, 1), default=Thresholds.pos, show_default=True, help=help_text)


def threshold_options(f):
    """--pos and --semi, the label rule's thresholds (tables/labels.py Thresholds, its defaults: GTA-UAV's)."""
    f = click.option("--semi", type=Finite(0, 1), default=Thresholds.semi, show_default=True,
                     help="IoU above this (up to --pos): semi-positive.")(f)
    return pos_option()(f)


TOP_K = 20  # retrieved tiles matched per image: the README's figures, in localize, locate and the demo alike


def top_k_option(per: str, option: str = "--top-k", default: int = TOP_K):
    """--top-k: how many of the best-ranked tiles are matched per ``per`` (the whole gallery when it has fewer).
    ``option`` and ``default``: a command whose rule differs (track's keyframes) takes another name and default."""
    return click.option(option, type=click.IntRange(1, None), default=default, show_default=True,
                        help=f"Retrieved tiles matched per {per}; the whole gallery when it has fewer.")


def overwrite_option(f):
    """The --overwrite flag every writing command takes."""
    return click.option("--overwrite", is_flag=True, help="Replace existing outputs instead of refusing.")(f)


def workers_option(what: str, note: str = ""):
    """--workers, one meaning in every command: how many of its jobs (``what``) run at once; default one per
    core, at most 8 (gtauav_build/cores.py); ``note``: where the command's default differs, and why."""
    return click.option("--workers", type=click.IntRange(1, 64), default=None,
                        help=f"How many {what} run at once (default: one per core, at most 8){note}.")


def dask_options(f):
    """--dask, --dask-scheduler-file and --dask-dashboard: run the command's jobs on a Dask cluster
    (docs/scale-out.md); the same outputs, byte for byte, as without."""
    f = click.option("--dask-dashboard", is_flag=True,
                     help="With --dask local: serve Dask's dashboard on :8787 while the command runs.")(f)
    f = click.option("--dask-scheduler-file", type=click.Path(dir_okay=False, path_type=Path), default=None,
                     envvar="GTAUAV_DASK_SCHEDULER_FILE",
                     help="Connect to the Dask scheduler that wrote this file (dask scheduler --scheduler-file; "
                          "env GTAUAV_DASK_SCHEDULER_FILE).")(f)
    return click.option("--dask", "dask", default=None, envvar="GTAUAV_DASK", metavar="local[:N]|tcp://HOST:8786",
                        help="Run the jobs on Dask: local[:N] starts N worker processes here, an address joins a "
                             "running cluster (env GTAUAV_DASK). Needs pip install 'gtauav[dask]'.")(f)


def executor_from(dask: str | None, scheduler_file: Path | None, dashboard: bool, workers: int | None = None,
                  processes: bool = False):
    """The executor (a context manager) that --dask / --dask-scheduler-file / --workers ask for.

    Args:
        dask: --dask.
        scheduler_file: --dask-scheduler-file.
        dashboard: --dask-dashboard.
        workers: --workers, for the local pool without a cluster.
        processes: a local pool of processes, not threads.

    Returns:
        cluster/executor.py's open_executor(...) context.
    """
    from ..cluster.pools import open_executor

    if dashboard and not (dask or "").startswith("local"):
        raise click.UsageError("--dask-dashboard serves a local cluster's dashboard: give --dask local[:N] with it")
    return open_executor(dask, str(scheduler_file) if scheduler_file else None, workers, processes,
                         dashboard=dashboard)


def cluster_from(dask: str | None, scheduler_file: Path | None, dashboard: bool, here=None):
    """A context yielding the Dask executor that --dask / --dask-scheduler-file ask for, or ``here`` without
    them: SERIAL where the command works in this process (tile streams its levels, eval and index embed), None
    where it opens its own local pool of --workers (localize, and render through executor_from): None never
    means "here"."""
    import contextlib

    if not (dask or scheduler_file or dashboard):
        return contextlib.nullcontext(here)
    return executor_from(dask, scheduler_file, dashboard)  # which refuses a dashboard without a local cluster


def dem_options(f):
    """--dem and --alt-ref: footprints (or views) on a terrain, and what each pose's altitude is measured from."""
    f = click.option("--alt-ref", type=click.Choice(["agl", "asl", "takeoff"]), default="agl", show_default=True,
                     help="What `alt` is measured from where the poses have no alt_ref column: the ground under the "
                          "camera, the DEM's datum (sea level), or the take-off point (DJI's RelativeAltitude; "
                          "give takeoff_elevation or takeoff_x, takeoff_y columns). asl and takeoff need --dem.")(f)
    return click.option("--dem", type=click.Path(dir_okay=False, exists=True, path_type=Path), default=None,
                        help="A DEM/DSM GeoTIFF (any CRS, heights in metres): footprints where the rays meet it, "
                             "not flat ground (docs/terrain.md).")(f)


def renamed(old: str, new: str, since: str = "0.2", **option):
    """Keep the spelling ``old`` of option ``new`` working for one release, with a warning (one name per meaning
    across commands, #27). Put it right under @click.command, above the options."""
    import functools

    dest = new.lstrip("-").replace("-", "_")
    hidden = "deprecated_" + old.lstrip("-").replace("-", "_")

    def decorate(f):
        @functools.wraps(f)
        def command(*args, **kwargs):
            value = kwargs.pop(hidden)
            if value is not None:
                from ..log import get_logger

                ctx = click.get_current_context()
                get_logger(ctx.info_name).warning(f"{old} is deprecated; it is {new} (the old spelling goes in {since})")
                if ctx.get_parameter_source(dest) == click.core.ParameterSource.COMMANDLINE and kwargs[dest] != value:
                    raise click.UsageError(f"{new} {kwargs[dest]} and {old} {value}: give {new} only")
                kwargs[dest] = value
            return f(*args, **kwargs)

        return click.option(old, hidden, default=None, hidden=True, help=f"Deprecated spelling of {new}.",
                            **option)(command)

    return decorate


OS_HINTS = {
    errno.EACCES: "check the permissions of that path, or write elsewhere",
    errno.EPERM: "check the permissions of that path, or write elsewhere",
    errno.EROFS: "the file system is read-only; give an output folder on a writable disk",
    errno.ENOSPC: "the disk is full; free space or write elsewhere, then rerun (it resumes)",
    errno.EDQUOT: "the disk quota is exceeded; free space or write elsewhere, then rerun (it resumes)",
    errno.ENOENT: "the path does not exist (was it removed while the command ran?)",
}


@contextlib.contextmanager
def errors_as_click():
    """GtauavError as a one-line click error with its exit code (2: usage, 1: data); an OSError with
    a path (read-only or full disk, permissions) as one line that says which path and what to do."""
    from ..errors import GtauavError

    try:
        yield
    except GtauavError as exc:
        if exc.exit_code == 2:
            raise click.UsageError(str(exc)) from None
        raise click.ClickException(str(exc)) from None
    except OSError as exc:
        if exc.filename is None or exc.errno not in OS_HINTS:
            raise
        raise click.ClickException(f"{exc.filename}: {exc.strerror}; {OS_HINTS[exc.errno]}") from None


class Group(click.Group):
    """A command group whose commands' errors all go through :func:`errors_as_click` (one handler
    for every command, nested groups included: their errors pass through the top group)."""

    def invoke(self, ctx):
        """Run the chosen command with its errors translated."""
        with errors_as_click():
            return super().invoke(ctx)


CHECKPOINT = click.option("--checkpoint", type=click.Path(dir_okay=False, exists=True, path_type=Path), default=None,
                          help="A checkpoint written by `gtauav train` (carries its model config).")
EMBEDDINGS = click.option("--embeddings", type=click.Path(file_okay=False, exists=True, path_type=Path), default=None,
                          help="Folder with queries/gallery embeddings (.parquet with id + embedding, or .npy in table "
                               "order).")
def hub_option(off_switch: bool = False):
    """--hub: timm's hub weights; ``off_switch`` adds --no-hub (train, whose recipe can turn the hub on)."""
    return click.option("--hub/--no-hub" if off_switch else "--hub", default=False,
                        help="With --pretrained: timm's hub weights for other names (needs a network).")


WEIGHTS_HELP = "a local state dict (.pth / .safetensors, timm key names); keys left random are reported"


def weights_option(help_prefix: str):
    """--weights, the backbone's local state dict (train and every command that builds a backbone)."""
    return click.option("--weights", type=click.Path(dir_okay=False, path_type=Path), default=None,
                        help=f"{help_prefix}{WEIGHTS_HELP}.")


def img_size_option(help_text: str):
    """--img-size, the square input size of a backbone (train and every command that builds one)."""
    return click.option("--img-size", type=click.IntRange(16, MAX_IMG_SIZE), default=128, show_default=True,
                        help=help_text)


BACKBONE = [
    click.option("--backbone", default=None,
                 help="A timm backbone with no training: random init, or with --pretrained / --weights."),
    click.option("--pretrained", is_flag=True, help="With --backbone: its packaged ImageNet weights (no network)."),
    hub_option(),
    weights_option("With --backbone: "),
    img_size_option("With --backbone: the square input size."),
    click.option("--seed", type=int, default=0, show_default=True, help="With --backbone and no weights: the random init."),
]
MODEL_SOURCE = [CHECKPOINT, EMBEDDINGS, *BACKBONE]


def model_source_options(f):
    """Where a command's embeddings come from: --checkpoint, --embeddings, or --backbone and its weights."""
    for option in reversed(MODEL_SOURCE):
        f = option(f)
    return f


def model_options(f):
    """The model a command embeds with itself: --checkpoint, or --backbone and its weights (no --embeddings)."""
    for option in reversed([CHECKPOINT, *BACKBONE]):
        f = option(f)
    return f


def model_from_options(backbone, pretrained, hub, weights, img_size, seed):
    """The untrained Encoder --backbone asks for (seeded), built only once the dataset has been checked
    (a LazyModel), or None without --backbone."""
    if backbone is None:
        if pretrained or weights or hub:
            raise click.UsageError("--pretrained, --hub and --weights go with --backbone NAME")
        return None
    from ..encode.source import LazyModel

    def build():
        import torch

        from ..learn.model import build_model

        torch.manual_seed(seed)
        return build_model(backbone, img_size, pretrained=pretrained, weights=weights, hub=hub)

    return LazyModel(build)


def lat_lon_callback(ctx, param, value):
    """LAT,LON in degrees (--near, --start) as a (lat, lon) pair."""
    if value is None:
        return None
    try:
        lat, lon = (float(v) for v in value.split(","))
    except ValueError:
        raise click.BadParameter(f"{value!r}: give LAT,LON in degrees, e.g. 46.52,6.63") from None
    from ..geo.crs import on_earth

    if not on_earth(lat, lon):  # nan,nan and 91,0 were taken and then ignored
        raise click.BadParameter(f"{value!r}: latitude within +-90 and longitude within +-180 degrees, e.g. 46.52,6.63")
    return lat, lon


def size_callback(ctx, param, value):
    """WIDTHxHEIGHT (--size of render and synth flight) as a (width, height) pair."""
    if value is None:
        return None
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"{value!r}: give WIDTHxHEIGHT, e.g. 512x384") from None
    if w < 1 or h < 1:
        raise click.BadParameter(f"{value!r}: both sides must be at least 1 pixel")
    return w, h
