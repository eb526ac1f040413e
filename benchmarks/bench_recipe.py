"""The paper's recipe, measured: precision, activation checkpointing and the gradient cache.

    python benchmarks/bench_recipe.py --device cuda            # the recipe: ViT-B/16 RoPE at 384 px, batch 64
    python benchmarks/bench_recipe.py --device cuda --batch 256 --chunk 32
    python benchmarks/bench_recipe.py                          # CPU rows: ViT-Ti/16 at 224 px, batch 32

For each precision (fp32, bf16, fp16 on a GPU; fp32 and bf16 on the CPU) and memory mode (plain,
--grad-checkpointing, --grad-cache CHUNK) it times `gtauav train`'s step (learn/step.py: forward of
both views, weighted-InfoNCE in fp32, backward, clip, AdamW) on random images with shared weights,
and prints images/s (drone + satellite), the peak memory, and on a GPU the model FLOPs utilisation:
forward FLOPs per image (counted by torch.utils.flop_counter on one image) x 3 for forward and
backward, x images/s, over the GPU's dense peak for that precision (--peak-tflops, else a table of
known GPUs). Recomputation (checkpointing, the cache's second forward) is not counted as useful
work, as MFU's definition wants. Then eval's embedding images/s per precision, and with
--train-pairs N the estimated wall time of 5 epochs (the cross-area run) at the fastest setting.

CPU peak memory is the process's peak resident set: each row runs in a fresh process (with --in-process, as
gpu_check.py --tiny runs it, in this one, and the CPU's peak is not shown). Run it alone.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# dense bf16/fp16 tensor-core peaks (TFLOP/s), fp32 without TF32; from the vendors' data sheets
PEAKS = {"H100": {"bf16": 989.0, "fp16": 989.0, "fp32": 67.0}, "H200": {"bf16": 989.0, "fp16": 989.0, "fp32": 67.0},
         "A100": {"bf16": 312.0, "fp16": 312.0, "fp32": 19.5}, "L4": {"bf16": 121.0, "fp16": 121.0, "fp32": 30.3},
         "4090": {"bf16": 165.0, "fp16": 165.0, "fp32": 82.6}}


def one_row(args) -> dict:
    """Time one (precision, mode) setting in this process; returns its figures."""
    import torch

    from gtauav_build.learn.loss import WeightedInfoNCE
    from gtauav_build.learn.model import build_model, set_grad_checkpointing
    from gtauav_build.learn.step import cached_backward, make_scaler, optimizer_step, plain_backward

    dev = torch.device(args.device)
    torch.manual_seed(0)
    model = build_model(args.backbone, args.img_size).to(dev).train()
    if args.mode == "checkpointing":
        set_grad_checkpointing(model)
    optim = torch.optim.AdamW(model.parameters(), lr=1e-4)
    scaler = make_scaler(args.precision, dev)
    d = torch.randn(args.batch, 3, args.img_size, args.img_size, device=dev)
    t = torch.randn(args.batch, 3, args.img_size, args.img_size, device=dev)
    iou = torch.rand(args.batch, device=dev)
    loss_fn = WeightedInfoNCE(5.0)

    def step():
        optim.zero_grad(set_to_none=True)
        if args.mode == "cache":
            cached_backward(model, model, d, t, iou, loss_fn, args.precision, dev, 1, scaler, args.chunk)
        else:
            plain_backward(model, model, d, t, iou, loss_fn, args.precision, dev, 1, scaler)
        optimizer_step(model, optim, scaler, 100.0)

    try:
        step()  # warm-up (and the allocator's first growth)
        if dev.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        for _ in range(args.steps):
            step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        secs = (time.perf_counter() - t0) / args.steps
    except torch.OutOfMemoryError:
        return {"oom": True}
    peak = torch.cuda.max_memory_allocated() / 2**30 if dev.type == "cuda" else \
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return {"images_per_s": 2 * args.batch / secs, "seconds_per_step": secs, "peak_gib": peak, "oom": False}


def forward_flops(backbone: str, img_size: int) -> float:
    """Forward FLOPs of one image through the backbone (torch's FLOP counter; a multiply-add is 2)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from gtauav_build.learn.model import build_model

    model = build_model(backbone, img_size).eval()
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model.encode(torch.randn(1, 3, img_size, img_size))
    return float(counter.get_total_flops())


def embed_rate(args, precision: str) -> float:
    import torch

    from gtauav_build.learn.model import build_model
    from gtauav_build.learn.step import autocast

    dev = torch.device(args.device)
    model = build_model(args.backbone, args.img_size).to(dev).eval()
    x = torch.randn(args.batch, 3, args.img_size, args.img_size, device=dev)
    with torch.no_grad(), autocast(precision, dev):
        model.encode(x)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(args.steps):
            model.encode(x)
        if dev.type == "cuda":
            torch.cuda.synchronize()
    return args.batch * args.steps / (time.perf_counter() - t0)


def row_in_a_process(args, precision: str, mode: str) -> dict | None:
    """One row timed in a fresh process (so that the CPU's peak resident set is the row's own); None: it failed."""
    cmd = [sys.executable, __file__, "--device", args.device, "--backbone", args.backbone, "--img-size",
           str(args.img_size), "--batch", str(args.batch), "--chunk", str(args.chunk), "--steps",
           str(args.steps), "--row", f"{precision}:{mode}"]
    out = subprocess.run(cmd, capture_output=True, text=True)
    try:
        return json.loads(out.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        print(f"{precision:9s} {mode:14s} failed: {out.stderr.strip().splitlines()[-1] if out.stderr else '?'}")
        return None


def row_in_process(args, precision: str, mode: str) -> dict:
    """One row timed in this process: a GPU's peak is still the row's own (reset per row), a CPU's is not (None)."""
    row = one_row(argparse.Namespace(**{**vars(args), "precision": precision, "mode": mode}))
    if not args.device.startswith("cuda") and not row["oom"]:
        row["peak_gib"] = None
    return row


def main(argv: list[str] | None = None) -> None:
    """The table; ``argv``: the command line's arguments (None: sys.argv's)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backbone", default=None, help="default: the recipe's ViT-B/16 on a GPU, vit_tiny_patch16_224 on CPU")
    ap.add_argument("--img-size", type=int, default=None, help="default: 384 on a GPU, 224 on the CPU")
    ap.add_argument("--batch", type=int, default=None, help="default: 64 on a GPU, 32 on the CPU")
    ap.add_argument("--chunk", type=int, default=None, help="--grad-cache chunk (default: batch / 4)")
    ap.add_argument("--steps", type=int, default=None, help="timed steps per row (default 10 on a GPU, 3 on the CPU)")
    ap.add_argument("--peak-tflops", type=float, default=None, help="the GPU's dense peak at bf16/fp16")
    ap.add_argument("--train-pairs", type=int, default=None, help="estimate 5 epochs over this many pairs")
    ap.add_argument("--precisions", default=None, help="comma list (default: fp32,bf16,fp16 on a GPU, fp32,bf16 on CPU)")
    ap.add_argument("--modes", default="plain,checkpointing,cache", help="comma list of memory modes")
    ap.add_argument("--in-process", action="store_true",
                    help="time every row in this process instead of a fresh one each (no CPU peak memory then)")
    ap.add_argument("--row", default=None, help=argparse.SUPPRESS)  # internal: one row as JSON
    args = ap.parse_args(argv)
    gpu = args.device.startswith("cuda")
    args.backbone = args.backbone or ("vit_base_patch16_rope_reg1_gap_256.sbb_in1k" if gpu else "vit_tiny_patch16_224")
    args.img_size = args.img_size or (384 if gpu else 224)
    args.batch = args.batch or (64 if gpu else 32)
    args.chunk = args.chunk or max(1, args.batch // 4)
    args.steps = args.steps or (10 if gpu else 3)
    if args.row:
        args.precision, args.mode = args.row.split(":")
        print(json.dumps(one_row(args)))
        return
    precisions = tuple(args.precisions.split(",")) if args.precisions else (("fp32", "bf16", "fp16") if gpu else
                                                                            ("fp32", "bf16"))
    flops = forward_flops(args.backbone, args.img_size)
    peak_table = None
    if gpu:
        import torch

        name = torch.cuda.get_device_name()
        peak_table = next((v for k, v in PEAKS.items() if k in name), None)
        print(f"GPU: {name}")
    print(f"{args.backbone} at {args.img_size} px, batch {args.batch}, grad-cache chunk {args.chunk}; "
          f"forward {flops / 1e9:.1f} GFLOPs per image")
    print(f"{'precision':9s} {'mode':14s} {'img/s':>8s} {'s/step':>7s} {'peak GiB':>9s} {'MFU':>6s}")
    best = None
    for precision in precisions:
        for mode in args.modes.split(","):
            row = row_in_process(args, precision, mode) if args.in_process else row_in_a_process(args, precision, mode)
            if row is None:
                continue
            if row["oom"]:
                print(f"{precision:9s} {mode:14s} out of memory")
                continue
            peak = args.peak_tflops if (args.peak_tflops and precision != "fp32") else (peak_table or {}).get(precision)
            mfu = f"{100 * 3 * flops * row['images_per_s'] / (peak * 1e12):5.1f}%" if (gpu and peak) else "    -"
            peak_gib = "-" if row["peak_gib"] is None else f"{row['peak_gib']:.2f}"
            print(f"{precision:9s} {mode:14s} {row['images_per_s']:8.1f} {row['seconds_per_step']:7.3f} "
                  f"{peak_gib:>9s} {mfu}")
            if best is None or row["seconds_per_step"] < best[1]:
                best = (f"{precision} {mode}", row["seconds_per_step"])
    for precision in precisions:
        print(f"eval embedding, {precision}: {embed_rate(args, precision):.1f} images/s")
    if args.train_pairs and best:
        steps = 5 * (args.train_pairs // args.batch)
        print(f"5 epochs over {args.train_pairs} pairs ({steps} steps) at {best[0]}: {steps * best[1] / 3600:.2f} h "
              "of training (without data loading or evaluation)")


if __name__ == "__main__":
    main()
