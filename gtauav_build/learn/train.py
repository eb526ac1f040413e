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

from ..dataset import Dataset
from ..errors import DatasetError, InputError, UsageError
from ..log import get_logger, progress_enabled
from ..tables.lock import locked
from . import distributed as D
from .data import PairBatches
from .loss import make_loss
from .model import DEFAULT_BACKBONE, build_model, check_init, load_checkpoint, save_checkpoint
from .sampler import MutuallyExclusiveBatchSampler

log = get_logger("train")


@dataclass
class TrainOptions:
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
    sampling: str = "mutually-exclusive"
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
    max_steps: int | None = None  # stop early (tests, smoke runs)


def _load_pairs(dataset: Path, opts: TrainOptions):
    ds = Dataset(dataset)
    ds.require("pairing")
    pairs = ds.read("pairs", ["query_id", "tile_id", "iou", "label", "split"]).to_pylist()
    q = {r["query_id"]: r["image"] for r in ds.read("queries", ["query_id", "image"]).to_pylist()}
    t = {r["tile_id"]: r["path"] for r in ds.read("tiles", ["tile_id", "path"]).to_pylist()}
    labels = {"positive"} if opts.train_pairs == "positive" else {"positive", "semipositive"}
    if opts.train_pairs not in ("positive", "positive+semipositive"):
        raise UsageError(f"--train-pairs {opts.train_pairs!r}: choose positive or positive+semipositive")
    train = [p for p in pairs if p["split"] == "train" and p["label"] in labels]
    if not train:
        raise DatasetError(f"{dataset}: no training pair ({opts.train_pairs}) in the train split")
    drone = [dataset / "drone" / "images" / q[p["query_id"]] for p in train]
    missing = sorted({str(p) for p in drone if not p.exists()})
    if missing:
        raise InputError(f"{len(missing)} drone image(s) missing, e.g. {', '.join(missing[:3])}; "
                         "render them with `gtauav render` or copy them into drone/images/")
    tiles = [dataset / t[p["tile_id"]] for p in train]
    return train, drone, tiles


def _schedule(step: int, total: int, warmup: int) -> float:
    if step < warmup:
        return (step + 1) / max(1, warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total - warmup))))


def _random_batches(n: int, batch: int, seed: int, epoch: int) -> list[list[int]]:
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    return [perm[i : i + batch].tolist() for i in range(0, n - batch + 1, batch)]


@locked("out")
def train(dataset: Path, out: Path, opts: TrainOptions, resume: bool = False, overwrite: bool = False,
          evaluator: Callable | None = None) -> dict:
    """Train on DATASET's train pairs into ``out``.

    ``evaluator(model, device) -> dict | None`` scores the model every ``opts.eval_every`` epochs
    (`gtauav train` passes eval's :func:`~gtauav_build.evaluate.run.quick_metrics`; learn never
    imports evaluate); without one, best.pt follows the training loss.
    """
    dataset, out = Path(dataset), Path(out)
    rank, size, device = D.init_from_env()
    if opts.device:
        device = torch.device(opts.device)
    if opts.batch_size % size:
        raise UsageError(f"--batch-size {opts.batch_size} must divide among {size} processes")
    if (out / "last.pt").exists() and not (resume or overwrite):
        raise DatasetError(f"{out} holds a run; pass --resume to continue it or --overwrite to start over")
    if not resume:
        check_init(opts.backbone, opts.pretrained, opts.weights, opts.hub)
    torch.manual_seed(opts.seed)
    pairs, drone, tiles = _load_pairs(dataset, opts)
    if opts.sampling == "mutually-exclusive":
        sampler = MutuallyExclusiveBatchSampler([p["query_id"] for p in pairs], [p["tile_id"] for p in pairs],
                                                opts.batch_size, seed=opts.seed)
        batches_of = sampler.batches
    elif opts.sampling == "random":
        sampler = None
        batches_of = lambda e: _random_batches(len(pairs), opts.batch_size, opts.seed, e)  # noqa: E731
    else:
        raise UsageError(f"--sampling {opts.sampling!r}: choose mutually-exclusive or random")

    start_epoch, step, best, history = 0, 0, -math.inf, []
    if resume and (out / "last.pt").exists():
        model, ckpt = load_checkpoint(out / "last.pt")
        start_epoch, step, best = ckpt["epoch"] + 1, ckpt["step"], ckpt.get("best", -math.inf)
        log.info(f"resuming {out} after epoch {ckpt['epoch']} (step {step})")
    else:
        model = build_model(opts.backbone, opts.img_size, opts.separate_weights, opts.pretrained,
                            Path(opts.weights) if opts.weights else None, opts.temperature, hub=opts.hub)
        ckpt = None
    model.config["train"] = asdict(opts)
    model.freeze(opts.freeze)
    model.to(device, memory_format=torch.channels_last)  # 1.3-1.6x faster convolutions on CPU (bench_train.py)
    net = model
    if size > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    loss_fn = make_loss(opts.loss, opts.k)
    optim = torch.optim.AdamW(model.parameters(), lr=opts.lr, weight_decay=opts.weight_decay)
    steps_per_epoch = len(batches_of(0))
    if steps_per_epoch == 0:
        raise DatasetError(f"{dataset}: {len(pairs)} training pairs cannot fill one batch of {opts.batch_size}")
    total = steps_per_epoch * opts.epochs
    warm = int(opts.warmup_epochs * steps_per_epoch)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: _schedule(s, total, warm))
    if ckpt is not None:
        optim.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
    batch_maker = PairBatches(drone, tiles, [p["iou"] for p in pairs], model.config, opts.augment, opts.seed)
    out.mkdir(parents=True, exist_ok=True)
    amp = device.type == "cuda"
    log_path = out / "log.jsonl"
    if ckpt is None and rank == 0:  # a fresh start: nothing of an earlier run may stay beside the new one
        for old in (log_path, out / "best.pt", out / "last.pt"):
            old.unlink(missing_ok=True)
    elif rank == 0:  # resuming: the log keeps the epochs last.pt holds, not those of an epoch cut short
        from ..tables.atomic import write_text_atomic

        kept = [r for r in read_history(out) if r["epoch"] < start_epoch]
        write_text_atomic(log_path, "".join(json.dumps(r) + "\n" for r in kept))

    from tqdm import tqdm

    for epoch in range(start_epoch, opts.epochs):
        batches = batches_of(epoch)
        unplaced = sampler.unplaced_share if sampler is not None else 0.0
        net.train()
        t0, seen, losses = time.perf_counter(), 0, []
        bar = tqdm(batches, desc=f"epoch {epoch + 1}/{opts.epochs}", unit="batch",
                   disable=not progress_enabled() or rank != 0, leave=False)
        for batch in bar:
            local = D.local_slice(batch)
            d, t, iou = batch_maker(local, epoch)
            d = d.to(device, memory_format=torch.channels_last)
            t = t.to(device, memory_format=torch.channels_last)
            iou = iou.to(device)
            with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=amp):
                qe, re = net(d, t)
            qe, re = D.gather_with_grad(qe.float()), D.gather_with_grad(re.float())
            iou_all = D.gather_with_grad(iou.float()) if size > 1 else iou.float()
            loss = loss_fn(qe, re, iou_all, model.scale())
            optim.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), opts.clip)
            optim.step()
            sched.step()
            step += 1
            seen += len(batch)
            losses.append(float(loss.detach()))
            bar.set_postfix(loss=f"{losses[-1]:.3f}", img_s=f"{2 * seen / (time.perf_counter() - t0):.0f}")
            if opts.max_steps and step >= opts.max_steps:
                break
        bar.close()
        secs = time.perf_counter() - t0
        record = {"epoch": epoch, "step": step, "seconds": secs, "loss": float(np.mean(losses)) if losses else None,
                  "images_per_s": 2 * seen / secs if secs else None, "lr": sched.get_last_lr()[0],
                  "temperature": float(1 / model.scale().detach()), "unplaced_pair_share": unplaced}
        if evaluator is not None and opts.eval_every and (epoch + 1) % opts.eval_every == 0 and rank == 0:
            record["eval"] = evaluator(model, device)
            model.train()
        score = (record.get("eval") or {}).get("recall@1", -record["loss"] if record["loss"] is not None else -1)
        if rank == 0:
            extra = {"epoch": epoch, "step": step, "optimizer": optim.state_dict(), "scheduler": sched.state_dict(),
                     "best": max(best, score)}
            # best.pt and the log line first, last.pt last: last.pt is the commit point a resume starts from
            if score > best:
                best = score
                save_checkpoint(out / "best.pt", model, extra)
            with open(log_path, "a") as fh:
                fh.write(json.dumps(record) + "\n")
            save_checkpoint(out / "last.pt", model, extra)
            log.info(f"epoch {epoch + 1}: loss {record['loss']:.4f}, {record['images_per_s']:.0f} img/s"
                     + (f", test R@1 {100 * record['eval']['recall@1']:.1f}%" if record.get("eval") else ""))
        history.append(record)
        if opts.max_steps and step >= opts.max_steps:
            break
    return {"history": history, "steps": step, "out": str(out), "train_pairs": len(pairs)}


def read_history(run: Path) -> list[dict]:
    """RUN/log.jsonl, one record per epoch (the last one written, so a resumed run counts each epoch once)."""
    records = {}
    path = Path(run) / "log.jsonl"
    for line in path.read_text().splitlines() if path.exists() else []:
        rec = json.loads(line)
        records[rec["epoch"]] = rec
    return [records[e] for e in sorted(records)]
