"""Loss cost and training throughput.

    python benchmarks/bench_train.py                 # CPU: loss at batch 128, backbones' img/s
    python benchmarks/bench_train.py --vit           # also ViT-B/16 at 384 px (bf16 on a GPU)
    python benchmarks/bench_train.py --loader DIR/dataset   # batches in this process vs DataLoader workers

--loader: `gtauav train`'s whole loop (decode, augment, forward, backward, step) on a real dataset
(DIR from `gtauav demo --quick`) with the demo's recipe, for --loader-workers 0 (this process, one image
cache) and worker processes; epoch 1 decodes every image, later epochs hit the caches.

The loss: our vectorised weighted-InfoNCE (forward + backward) against a
per-row Python loop of the same formula, in the style of the official code.
Throughput: forward + backward + AdamW step on random images, batch 64,
shared weights, both views (images/s counts drone and satellite images).
EfficientNet-Lite0 (the demo's pretrained backbone) with every layer trained and
with the stem + 3 stages frozen (`--freeze 3`), in torch's default memory format
and in channels_last (what `gtauav train` uses).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def per_row_loss(q, r, iou, scale, k):
    n = len(q)
    total = 0.0
    for a, b in ((q, r), (r, q)):
        logits = scale * a @ b.T
        for i in range(n):
            alpha = torch.sigmoid(k * iou[i])
            logp = torch.log_softmax(logits[i], 0)
            total = total - alpha * logp[i] - (1 - alpha) * logp.mean()
    return total / (2 * n)


def time_loss(fn, n=128, d=768, reps=20):
    q = torch.nn.functional.normalize(torch.randn(n, d), dim=1).requires_grad_()
    r = torch.nn.functional.normalize(torch.randn(n, d), dim=1).requires_grad_()
    iou = torch.rand(n)
    scale = torch.tensor(10.0, requires_grad=True)
    fn(q, r, iou, scale).backward()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn(q, r, iou, scale).backward()
    return (time.perf_counter() - t0) / reps * 1000


def throughput(backbone, img, batch, device, steps=6, bf16=False, freeze=-1, channels_last=False):
    from gtauav_build.learn.loss import WeightedInfoNCE
    from gtauav_build.learn.model import build_model

    fmt = torch.channels_last if channels_last else torch.contiguous_format
    model = build_model(backbone, img)
    model.freeze(freeze)
    model = model.to(device, memory_format=fmt).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    loss_fn = WeightedInfoNCE(5.0)
    d = torch.randn(batch, 3, img, img, device=device).to(memory_format=fmt)
    t = torch.randn(batch, 3, img, img, device=device).to(memory_format=fmt)
    iou = torch.rand(batch, device=device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()

    def one():
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16):
            qe, re = model(d, t)
        loss = loss_fn(qe.float(), re.float(), iou, model.scale())
        opt.zero_grad()
        loss.backward()
        opt.step()

    one()
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        one()
    if device.type == "cuda":
        torch.cuda.synchronize()
    rate = 2 * batch * steps / (time.perf_counter() - t0)
    mem = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else None
    return rate, mem


def loader_comparison(dataset: Path, workers: list[int], epochs: int) -> None:
    import tempfile

    from gtauav_build.learn.train import TrainOptions, train
    from gtauav_build.pipeline.demo import BACKBONE, QUICK

    print(f"device: cpu, {torch.get_num_threads()} threads; {dataset}; {BACKBONE} (ImageNet), --freeze {QUICK.freeze}, "
          f"{QUICK.img_size} px, batch {QUICK.batch_size}, {QUICK.train_pairs} pairs, {epochs} epochs")
    for n in workers:
        opts = TrainOptions(backbone=BACKBONE, pretrained=True, freeze=QUICK.freeze, img_size=QUICK.img_size,
                            epochs=epochs, batch_size=QUICK.batch_size, lr=QUICK.lr, temperature=0.1,
                            train_pairs=QUICK.train_pairs, eval_every=0, loader_workers=n)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            h = train(dataset, Path(tmp) / "run", opts).history
            wall = time.perf_counter() - t0
        later = [r["images_per_s"] for r in h[1:]]
        print(f"--loader-workers {n}: epoch 1 {h[0]['images_per_s']:.0f} images/s, later epochs "
              f"{sum(later) / len(later):.0f} images/s; {wall:.1f} s for the run (model build and checkpoints included)")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vit", action="store_true")
    ap.add_argument("--loader", type=Path, default=None, metavar="DATASET")
    ap.add_argument("--loader-workers", default="0,1,2", help="--loader: the worker counts to compare")
    ap.add_argument("--epochs", type=int, default=4)
    args = ap.parse_args()
    if args.loader is not None:
        loader_comparison(args.loader, [int(w) for w in args.loader_workers.split(",")], args.epochs)
        return
    from gtauav_build.learn.loss import WeightedInfoNCE

    ours = time_loss(WeightedInfoNCE(5.0))
    naive = time_loss(lambda q, r, i, s: per_row_loss(q, r, i, s, 5.0), reps=3)
    print(f"weighted-InfoNCE, batch 128, 768-d, fwd+bwd: {ours:.2f} ms (per-row loop {naive:.1f} ms, {naive / ours:.0f}x)")
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    print(f"device: {torch.cuda.get_device_name() if dev.type == 'cuda' else f'cpu, {torch.get_num_threads()} threads'}")
    rate, mem = throughput("mobilenetv3_small_100", 128, 64, dev, bf16=dev.type == "cuda")
    print(f"mobilenetv3_small_100 @128 px, batch 64: {rate:.0f} images/s" + (f", {mem:.1f} GiB peak" if mem else ""))
    for img in (96, 128):
        for freeze in (-1, 3):
            rates = [throughput("tf_efficientnet_lite0", img, 32, dev, bf16=dev.type == "cuda", freeze=freeze,
                                channels_last=cl)[0] for cl in (False, True)]
            print(f"tf_efficientnet_lite0 @{img} px, batch 32, {'all layers' if freeze < 0 else f'--freeze {freeze}'}: "
                  f"{rates[0]:.0f} images/s, channels_last {rates[1]:.0f} ({rates[1] / rates[0]:.2f}x)")
    if args.vit:
        rate, mem = throughput("vit_base_patch16_384", 384, 64 if dev.type == "cuda" else 8, dev, steps=4,
                               bf16=dev.type == "cuda")
        print(f"vit_base_patch16_384 @384 px{' bf16' if dev.type == 'cuda' else ''}: {rate:.1f} images/s"
              + (f", {mem:.1f} GiB peak" if mem else ""))


if __name__ == "__main__":
    main()
