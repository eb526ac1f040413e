"""The GPU check in one command (#39): training, embedding and matching rates on the device there is.

    python benchmarks/gpu_check.py                  # on a GPU: the paper's recipe, under 8 minutes
    python benchmarks/gpu_check.py --tiny           # anywhere: every row at toy sizes (the suite runs this)

Prints, from benchmarks/bench_recipe.py: the paper's recipe (ViT-B/16 RoPE at 384 px, batch 64) in images/s,
its seconds a step, peak memory and model FLOPs utilisation in fp32, bf16 and fp16 (the CPU: fp32 and bf16),
plain, with activation checkpointing and with the gradient cache; eval's embedding rate per precision. Then
each learned matcher the install has (registry: xfeat, xfeat-lg, aliked-lg, disk-lg; sift for scale): the
seconds a query spends on one tile pair (features of a 640 x 480 view and a 384 x 384 tile, and their
matching), the median of 5 after a warm-up. Every row says the device it ran on. Run it alone.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def recipe(device: str, tiny: bool) -> int:
    """bench_recipe.py's table on ``device``; its exit code. At toy sizes (``tiny``) in this process, rows and all
    (the suite runs it: fresh processes would each import torch again)."""
    if not tiny:
        return subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_recipe.py"), "--device", device]).returncode
    spec = importlib.util.spec_from_file_location("bench_recipe", ROOT / "benchmarks" / "bench_recipe.py")
    bench_recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_recipe)
    bench_recipe.main(["--device", device, "--backbone", "vit_tiny_patch16_224", "--img-size", "32", "--batch", "4",
                       "--steps", "1", "--precisions", "fp32", "--modes", "plain,cache", "--in-process"])
    return 0


def texture(rng, h: int, w: int) -> np.ndarray:
    """A grey image with structure at several scales (what a matcher needs to find anything)."""
    import cv2

    img = np.zeros((h, w), np.float32)
    for k in (3, 9, 27):
        img += cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), k) * k
    img -= img.min()
    return (255 * img / max(img.max(), 1e-6)).astype(np.uint8)


def matcher_seconds(name: str, device: str, tiny: bool) -> float | None:
    """Median seconds of one view-tile match with ``name`` on ``device``; None when it is not installed."""
    from gtauav_build.matching.learned import check_weights
    from gtauav_build.matching.match import Detector, MatchOptions
    from gtauav_build.matching.registry import spec_of

    spec = spec_of(name)
    if spec.learned:
        try:
            check_weights(name)
        except Exception as exc:  # not installed here: say so, do not fail the check
            print(f"{name:10s} not available ({str(exc)[:80]})")
            return None
    det = Detector(MatchOptions(matcher=name, device=device))
    rng = np.random.default_rng(0)
    view = texture(rng, *((120, 160) if tiny else (480, 640)))
    side = view.shape[0] * 4 // 5  # the tile: a square part of the view
    times = []
    for i in range(1 if tiny else 6):
        t0 = time.perf_counter()
        a, b = det.detect(view), det.detect(np.ascontiguousarray(view[:side, :side]))
        if len(a.points) and len(b.points):
            det.matcher.match(a, b)
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:] if len(times) > 1 else times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None, help="default: cuda when there is one, else cpu")
    ap.add_argument("--tiny", action="store_true", help="toy sizes, so it runs anywhere in seconds")
    ap.add_argument("--matchers", default="sift,xfeat,xfeat-lg,aliked-lg,disk-lg")
    args = ap.parse_args()
    import torch

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    where = torch.cuda.get_device_name() if device.startswith("cuda") else "CPU"
    print(f"gpu_check on {device} ({where}), torch {torch.__version__}")
    t0 = time.perf_counter()
    code = recipe(device, args.tiny)
    print(f"matcher    s/query (one view-tile pair, {'toy' if args.tiny else '640 x 480 view, 384 tile'})")
    for name in args.matchers.split(","):
        s = matcher_seconds(name, device, args.tiny)
        if s is not None:
            print(f"{name:10s} {s:.3f}")
    print(f"gpu_check took {time.perf_counter() - t0:.0f} s")
    sys.exit(code)


if __name__ == "__main__":
    main()
