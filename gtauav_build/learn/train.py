"""`gtauav train`: the training loop (single process or torchrun data-parallel).

Resume: RUN/last.pt holds the model, optimizer, schedule, epoch and step.
Sampler order and augmentations are functions of (seed, epoch, pair), so a
resumed run draws exactly the batches the uninterrupted run would have.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from ..dataset import Dataset
from ..errors import DatasetError, InputError, UsageError
from ..log import get_logger, progress_enabled
from ..tables.atomic import write_text_atomic
from ..tables.labels import label_set
from ..tables.lock import locked
from ..tables.reports import BEST_PT, LAST_PT, TRAIN_LOG
from . import EMBED_BATCH
from . import distributed as D
from .data import EpochBatches, PairBatches, pair_loader
from .loss import make_loss
from .mining import mine, model_digest, save_table, saved_table
from .model import DEFAULT_BACKBONE, build_model, check_init, load_checkpoint, save_checkpoint, set_grad_checkpointing
from .sampler import MutuallyExclusiveBatchSampler
from .step import PRECISIONS, cached_backward, make_scaler, optimizer_step, plain_backward, resolve_precision

log = get_logger("train")

SAMPLERS = ("mes", "geo", "mined", "random")  # --sampler (docs/training.md)
MES_SAMPLERS = ("mes", "geo", "mined")  # mutually exclusive batches


@dataclass
class TrainOptions:
    """`gtauav train`'s settings (docs/training.md); they are recorded in every checkpoint."""
    backbone: str = DEFAULT_BACKBONE
    img_size: int = 128
    separate_weights: bool = False
    pretrained: bool = False
    hub: bool = False  # with pretrained: timm's hub for names without a packaged source
    weights: str | None = None
    freeze: int = -1  # stem + this many stages frozen (-1: train every layer)
    loss: str = "weighted-infonce"
    k: float = 5.0
    temperature: float = 1.0
    train_pairs: str = "positive+semipositive"
    sampler: str = "mes"  # mes | geo | mined | random (learn/sampler.py, learn/mining.py)
    epochs: int = 5
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 0.01
    warmup_epochs: float = 0.5
    clip: float = 5.0
    seed: int = 0
    eval_every: int = 1
    augment: bool = True
    device: str | None = None
    loader_workers: int = 0  # DataLoader worker processes; 0 loads in this process (benchmarks/bench_train.py --loader)
    max_steps: int | None = None  # stop early (tests, smoke runs)
    label_smoothing: float = 0.0  # mixes each InfoNCE target row with the uniform one (the official InfoNCE: 0.1)
    precision: str = "auto"  # fp32 | bf16 | fp16 | auto (bf16 on GPUs that have it, fp16 on others; fp32 on the CPU)
    grad_checkpointing: bool = False  # timm's activation checkpointing: less memory, about a third more compute
    grad_cache: int = 0  # embed the batch in chunks of this many pairs (gradient cache); 0 = the whole batch at once
    recipe: str | None = None  # the named recipe the defaults came from (recipes.py), recorded with the run


def _load_pairs(dataset: Path, opts: TrainOptions):
    ds = Dataset(dataset)
    ds.require("pairing")
    pairs = ds.read("pairs", ["query_id", "tile_id", "iou", "label", "split"]).to_pylist()
    q = {r["query_id"]: r["image"] for r in ds.read("queries", ["query_id", "image"]).to_pylist()}
    tile_rows = ds.read("tiles", ["tile_id", "path", "center_x", "center_y", *(["map"] if ds.is_multi_map else [])]
                        ).to_pylist()
    t = {r["tile_id"]: r["path"] for r in tile_rows}
    maps = {m.name: i for i, m in enumerate(ds.maps())}
    centre = {r["tile_id"]: (r["center_x"] + 1e9 * maps.get(r.get("map"), 0), r["center_y"]) for r in tile_rows}
    labels = label_set(opts.train_pairs, "--train-pairs")
    train = [p for p in pairs if p["split"] == "train" and p["label"] in labels]
    if not train:
        raise DatasetError(f"{dataset}: no training pair ({opts.train_pairs}) in the train split")
    for p in train:  # where the pair is on the ground (its tile's centre; maps of a multi-map dataset kept apart)
        p["x"], p["y"] = centre[p["tile_id"]]
    drone = [ds.image(q[p["query_id"]]) for p in train]
    missing = sorted({str(p) for p in drone if not p.exists()})
    if missing:
        raise InputError(f"{len(missing)} drone image(s) missing, e.g. {', '.join(missing[:3])}; "
                         "render them with `gtauav render` or copy them into drone/images/")
    tiles = [ds.tile_image(t[p["tile_id"]]) for p in train]
    return train, drone, tiles


def _schedule(step: int, total: int, warmup: int) -> float:
    if step < warmup:
        return (step + 1) / max(1, warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total - warmup))))


def _random_batches(n: int, batch: int, seed: int, epoch: int) -> list[list[int]]:
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    return [perm[i : i + batch].tolist() for i in range(0, n - batch + 1, batch)]


@dataclass
class TrainSummary:
    """What a run did: one record per epoch (as in RUN/log.jsonl), the optimizer steps, the pairs."""

    history: list[dict]
    steps: int
    out: Path
    train_pairs: int

    def lines(self) -> list[str]:
        """The summary gtauav train logs."""
        last = self.history[-1] if self.history else {}
        out = [f"{self.train_pairs} training pairs, {self.steps} steps, {len(self.history)} epoch(s) this run"]
        failed = sum(1 for h in self.history if (h.get("eval") or {}).get("error"))
        if failed:
            out.append(f"{failed} evaluation(s) failed ({TRAIN_LOG} says why); {BEST_PT} followed the loss there")
        if last.get("loss") is not None:
            out.append(f"last epoch: loss {last['loss']:.4f}, {last['images_per_s']:.0f} img/s")
        return out


@dataclass
class _State:
    """What a resume restores: the model, the optimizer state, where the run stands."""

    model: object
    ckpt: dict | None
    start_epoch: int = 0
    step: int = 0
    best: float = -math.inf


@locked("out", reads=("dataset",))
def train(dataset: Path, out: Path, opts: TrainOptions, resume: bool = False, overwrite: bool = False,
          evaluator: Callable | None = None) -> TrainSummary:
    """Train on DATASET's train pairs into ``out`` (last.pt, best.pt, log.jsonl).

    Args:
        dataset: the paired dataset; a reader lock is held on it.
        out: the run folder; its own lock is held.
        opts: the TrainOptions.
        resume: continue the run in ``out`` from last.pt (with its own options).
        overwrite: start anew over a run in ``out``.
        evaluator: ``evaluator(model, device) -> dict`` scores the model every ``opts.eval_every`` epochs
            (`gtauav train` passes eval's :func:`~gtauav_build.evaluate.run.quick_metrics`; learn never imports
            evaluate); without one, best.pt follows the training loss.

    Returns:
        The TrainSummary.

    Raises:
        UsageError, DatasetError: one line naming the option or what the data lacks.
    """
    dataset, out = Path(dataset), Path(out)
    rank, size, device = D.init_from_env()
    if opts.device:
        device = torch.device(opts.device)
    if opts.batch_size % size:
        raise UsageError(f"--batch-size {opts.batch_size} must divide among {size} processes")
    _check_start(out, opts, resume, overwrite)
    if not resume:
        check_init(opts.backbone, opts.pretrained, opts.weights, opts.hub)
    torch.manual_seed(opts.seed)
    pairs, drone, tiles = _load_pairs(dataset, opts)
    sampler, batches_of = _batch_plan(pairs, opts)
    steps_per_epoch = len(batches_of(0))
    if steps_per_epoch == 0:
        raise DatasetError(_no_batch(dataset, len(pairs), opts))

    state = _start(out, opts, resume)
    model = state.model
    net = _place_model(dataset, out, state, opts, device, size)
    optim, sched = _optimizer(model, opts, steps_per_epoch, state.ckpt)
    epochs = EpochBatches(batches_of, D.local_slice if size > 1 else None)
    loader = pair_loader(PairBatches(drone, tiles, [p["iou"] for p in pairs], model.config, opts.augment, opts.seed),
                         epochs, opts.loader_workers, pin=device.type == "cuda")
    out.mkdir(parents=True, exist_ok=True)
    if rank == 0:
        _prepare_log(out, state)
    loss_fn = make_loss(opts.loss, opts.k, opts.label_smoothing)

    history, step, best = [], state.step, state.best
    for epoch in range(state.start_epoch, opts.epochs):
        if opts.sampler == "mined":
            _mine_epoch(out, sampler, model, (drone, tiles), opts, epoch, device, rank, size)
        epochs.set_epoch(epoch)
        record, step = _train_epoch(net, model, loader, loss_fn, optim, sched, opts, epoch, step, device, rank, size)
        record["unplaced_pair_share"] = _unplaced(sampler, epoch)
        if evaluator is not None and opts.eval_every and (epoch + 1) % opts.eval_every == 0 and rank == 0:
            record["eval"] = evaluator(model, device)
            model.train()
            if (record["eval"] or {}).get("error"):
                log.warning(f"epoch {epoch + 1}: the evaluation failed ({record['eval']['error']}); {BEST_PT} "
                            "follows the training loss for this epoch")
        if rank == 0:
            best = _commit_epoch(out, model, optim, sched, record, best)
        history.append(record)
        if opts.max_steps and step >= opts.max_steps:
            break
    return TrainSummary(history, step, out, len(pairs))


def _no_batch(dataset: Path, n_pairs: int, opts: TrainOptions) -> str:
    why = (" with mutually exclusive sampling (no drone image or tile twice in a batch, and no member paired "
           f"with another's tile; --sampler {opts.sampler})" if opts.sampler in MES_SAMPLERS else "")
    return (f"{dataset}: {n_pairs} training pairs cannot fill one batch of {opts.batch_size}{why}; "
            "lower --batch-size, pair more poses, or use --train-pairs positive+semipositive")


def _place_model(dataset: Path, out: Path, state, opts: TrainOptions, device, size: int):
    """The run's model configured (its record of the run and data, frozen stages, checkpointing) on ``device``;
    returns what the steps call: the model, or its DDP wrapper across ``size`` processes."""
    model = state.model
    data = training_data(dataset)
    if state.ckpt is not None:
        _check_resume(out, state.ckpt["config"], opts, data)
    model.config["train"] = asdict(opts)
    model.config["train_data"] = data
    model.freeze(opts.freeze)
    if opts.grad_checkpointing:
        set_grad_checkpointing(model)
    model.to(device, memory_format=torch.channels_last)  # 1.3-1.6x faster convolutions on CPU (bench_train.py)
    if size == 1:
        return model
    return torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)


def _check_start(out: Path, opts: TrainOptions, resume: bool, overwrite: bool) -> None:
    """Refuse options that cannot work and a run folder that --resume / --overwrite do not account for."""
    if opts.loader_workers < 0:
        raise UsageError(f"--loader-workers {opts.loader_workers}: must be 0 (load in this process) or more")
    _check_memory_options(opts)
    if (out / LAST_PT).exists() and not (resume or overwrite):
        raise DatasetError(f"{out} holds a run; pass --resume to continue it or --overwrite to start over")
    if resume and not (out / LAST_PT).exists():
        left = [p.name for p in (out / BEST_PT, out / TRAIN_LOG) if p.exists()]
        if left and not overwrite:  # never delete what an interrupted or foreign run left, on a resume
            raise DatasetError(f"{out}: nothing to resume (no {LAST_PT}) but {' and '.join(left)} are there, left as "
                               "they are; pass --overwrite to start over")
        log.info(f"{out}: nothing to resume (no {LAST_PT}); training from the start")


def _check_memory_options(opts: TrainOptions) -> None:
    """One-line refusals of precision, gradient-cache and label-smoothing values that cannot work."""
    if opts.sampler not in SAMPLERS:
        raise UsageError(f"--sampler {opts.sampler!r}: choose one of {', '.join(SAMPLERS)}")
    if opts.precision not in PRECISIONS:
        raise UsageError(f"--precision {opts.precision!r}: choose one of {', '.join(PRECISIONS)}")
    if opts.grad_cache < 0:
        raise UsageError(f"--grad-cache {opts.grad_cache}: give a chunk of at least 1 pair (0 turns it off)")
    if not 0 <= opts.label_smoothing < 1:
        raise UsageError(f"--label-smoothing {opts.label_smoothing}: give a value in [0, 1)")


def _batch_plan(pairs: list[dict], opts: TrainOptions):
    """(the mutually exclusive sampler or None, batches_of(epoch) -> lists of pair indices)."""
    if opts.sampler in MES_SAMPLERS:
        where = [(p["x"], p["y"]) for p in pairs] if opts.sampler == "geo" else None
        sampler = MutuallyExclusiveBatchSampler([p["query_id"] for p in pairs], [p["tile_id"] for p in pairs],
                                                opts.batch_size, seed=opts.seed, positions=where)
        return sampler, sampler.batches
    if opts.sampler == "random":
        return None, lambda e: _random_batches(len(pairs), opts.batch_size, opts.seed, e)
    raise UsageError(f"--sampler {opts.sampler!r}: choose one of {', '.join(SAMPLERS)}")


def _mine_epoch(out: Path, sampler, model, paths: tuple, opts: TrainOptions, epoch: int, device, rank: int,
                size: int) -> None:
    """Give the sampler ``epoch``'s hard tiles: RUN/mined.npz's when it holds this epoch's from these weights
    (a resume within the epoch), else mined now by the model (rank 0's table, for every process) and saved."""
    digest = model_digest(model)
    hard = saved_table(out, epoch, digest)
    if hard is None:
        log.info(f"epoch {epoch + 1}: mining each drone image's nearest wrong tiles")
        hard = mine(model, sampler, *paths, device, resolve_precision(opts.precision, device), EMBED_BATCH)
        model.train()
        if size > 1:
            hard = D.broadcast_array(hard, device)
        if rank == 0:
            save_table(out, epoch, digest, hard)
    sampler.set_hard_tiles(epoch, hard)


def _unplaced(sampler, epoch: int) -> float:
    """Share of the epoch's pairs the mutually exclusive sampler could not place in a batch."""
    if sampler is None:
        return 0.0
    sampler.batches(epoch)  # cached: the batches the loader drew
    return sampler.unplaced_share


# what a resume may change: how long and where it runs, how often it is scored; anything else would make
# another run under this one's name (and its recorded options would no longer say what trained it)
RESUMABLE = ("epochs", "max_steps", "workers", "loader_workers", "device", "eval_every", "grad_checkpointing", "grad_cache")


def training_data(dataset: Path) -> dict:
    """What the run trains on: fingerprints of the pair and query tables (size and sampled SHA-256)."""
    return Dataset.of(dataset).fingerprints(("pairs", "queries"))


def _check_resume(out: Path, config: dict, opts: TrainOptions, data: dict) -> None:
    """Refuse a resume with other options than the run's (but RESUMABLE ones) or on re-paired data."""
    before, now = config.get("train") or {}, asdict(opts)
    changed = [k for k in now if k not in RESUMABLE and k in before and before[k] != now[k]]
    if changed:
        detail = ", ".join(f"--{k.replace('_', '-')} {now[k]!r} (the run's: {before[k]!r})" for k in changed[:4])
        raise UsageError(f"--resume {out}: {detail}; resume with the run's options, or start over with --overwrite")
    if config.get("train_data") not in (None, data):
        raise DatasetError(f"--resume {out}: the dataset's pairs or queries changed since this run started (paired "
                           "again?); start over with --overwrite")


def _start(out: Path, opts: TrainOptions, resume: bool) -> _State:
    """The model of RUN/last.pt and where it stopped (``resume``), else a new model."""
    if resume and (out / LAST_PT).exists():
        model, ckpt = load_checkpoint(out / LAST_PT)
        log.info(f"resuming {out} after epoch {ckpt['epoch']} (step {ckpt['step']})")
        return _State(model, ckpt, ckpt["epoch"] + 1, ckpt["step"], ckpt.get("best", -math.inf))
    model = build_model(opts.backbone, opts.img_size, opts.separate_weights, opts.pretrained,
                        Path(opts.weights) if opts.weights else None, opts.temperature, hub=opts.hub)
    return _State(model, None)


def _optimizer(model, opts: TrainOptions, steps_per_epoch: int, ckpt: dict | None):
    """AdamW with linear warm-up then cosine decay, restored from ``ckpt`` on a resume."""
    optim = torch.optim.AdamW(model.parameters(), lr=opts.lr, weight_decay=opts.weight_decay)
    total = steps_per_epoch * opts.epochs
    warm = int(opts.warmup_epochs * steps_per_epoch)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: _schedule(s, total, warm))
    if ckpt is not None:
        optim.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
    return optim, sched


def _prepare_log(out: Path, state: _State) -> None:
    """A fresh start leaves nothing of an earlier run; a resume keeps the log lines of the epochs
    last.pt holds, not those of an epoch cut short."""
    log_path = out / TRAIN_LOG
    if state.ckpt is None:
        for old in (log_path, out / BEST_PT, out / LAST_PT):
            old.unlink(missing_ok=True)
        return
    kept = [r for r in read_history(out) if r["epoch"] < state.start_epoch]
    write_text_atomic(log_path, "".join(json.dumps(r) + "\n" for r in kept))


def _train_epoch(net, model, loader, loss_fn, optim, sched, opts, epoch, step, device, rank, size):
    """One epoch of steps; returns its log record and the step count after it."""
    net.train()
    t0, seen, losses = time.perf_counter(), 0, []
    bar = tqdm(loader, desc=f"epoch {epoch + 1}/{opts.epochs}", unit="batch",
               disable=not progress_enabled() or rank != 0, leave=False)
    precision = resolve_precision(opts.precision, device)
    scaler = make_scaler(precision, device)
    for d, t, iou in bar:
        d = d.to(device, memory_format=torch.channels_last, non_blocking=True)
        t = t.to(device, memory_format=torch.channels_last, non_blocking=True)
        iou = iou.to(device, non_blocking=True)
        optim.zero_grad(set_to_none=True)
        if opts.grad_cache and opts.grad_cache < len(d):
            loss, n = cached_backward(net, model, d, t, iou, loss_fn, precision, device, size, scaler, opts.grad_cache)
        else:
            loss, n = plain_backward(net, model, d, t, iou, loss_fn, precision, device, size, scaler)
        optimizer_step(model, optim, scaler, opts.clip)
        sched.step()
        step += 1
        seen += n
        losses.append(float(loss.detach()))
        bar.set_postfix(loss=f"{losses[-1]:.3f}", img_s=f"{2 * seen / (time.perf_counter() - t0):.0f}")
        if opts.max_steps and step >= opts.max_steps:
            break
    bar.close()
    secs = time.perf_counter() - t0
    return {"epoch": epoch, "step": step, "seconds": secs, "loss": float(np.mean(losses)) if losses else None,
            "images_per_s": 2 * seen / secs if secs else None, "lr": sched.get_last_lr()[0],
            "temperature": float(1 / model.scale().detach())}, step


def _commit_epoch(out: Path, model, optim, sched, record: dict, best: float) -> float:
    """best.pt (when the score beats ``best``) and the log line first, last.pt last: last.pt is the
    commit point a resume starts from. The score: test R@1 when evaluated, else minus the loss."""
    score = (record.get("eval") or {}).get("recall@1", -record["loss"] if record["loss"] is not None else -1)
    record["best_by"] = "recall@1" if "recall@1" in (record.get("eval") or {}) else "loss"
    extra = {"epoch": record["epoch"], "step": record["step"], "optimizer": optim.state_dict(),
             "scheduler": sched.state_dict(), "best": max(best, score)}
    if score > best:
        best = score
        save_checkpoint(out / BEST_PT, model, extra)
    with open(out / TRAIN_LOG, "a") as fh:
        fh.write(json.dumps(record) + "\n")
    save_checkpoint(out / LAST_PT, model, extra)
    log.info(f"epoch {record['epoch'] + 1}: loss {record['loss']:.4f}, {record['images_per_s']:.0f} img/s"
             + (f", test R@1 {100 * record['eval']['recall@1']:.1f}%" if record["best_by"] == "recall@1" else ""))
    return best


def read_history(run: Path) -> list[dict]:
    """RUN/log.jsonl, one record per epoch (the last one written, so a resumed run counts each epoch once)."""
    records = {}
    path = Path(run) / TRAIN_LOG
    for line in path.read_text().splitlines() if path.exists() else []:
        rec = json.loads(line)
        records[rec["epoch"]] = rec
    return [records[e] for e in sorted(records)]
