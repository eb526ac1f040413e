"""Fixes that do not lie: `gtauav locate` on frames of 3D flights, the share of fixes more than 20 m off per matcher.

    python benchmarks/bench_fixes.py                                   # village and mixed, sift, xfeat, xfeat-lg
    python benchmarks/bench_fixes.py --matchers sift,xfeat,xfeat-lg,aliked-lg --work bench-track

The flights and maps are bench_track.py's 3D cases (built there once and reused with the same --work): a 60 s
flight rendered on the world's DSM under one sun, the map its true ortho under another sun, tiled at zooms 1-4
and indexed with the packaged tf_efficientnet_lite0. Every ``--every``-th frame (40 of 600) is written as a JPEG
the way a DJI photo carries its pose: XMP drone-dji RelativeAltitude (the flight's constant height over its
take-off; the ground under the drone changes) and, but for village-no-heading, the gimbal's pitch, yaw and
roll. Cases:

- **village-no-heading**: the village flight (80 m, 10 degrees off nadir) without gimbal angles:
  `--assume-nadir --hfov 60` (the issue's case: the SRT of a manual flight has no gimbal yaw). The fix is the point
  under a camera assumed vertical, so a 10-degree tilt alone puts it ~14 m from the truth;
- **village-gimbal**: the same frames with the gimbal's angles;
- **village-sequence**: those again with `--sequence --radius 150`: after a fix, the next photo (1.5 s on) is
  searched among the tiles within 150 m of it (the whole gallery when that finds nothing);
- **mixed-gimbal**: the mixed flight (120 m, 25 degrees off nadir, fields, forest, a village).

`locate INDEX PHOTOS --top-k 10` over the whole gallery (retrieval, no --near). Printed per case and matcher:
photos, placed, within 5 m and within 20 m of the truth (the camera's ground position), placed more than 20 m
off (the confident wrong fixes, and their share of the placed), refused as ambiguous (matching/evidence.py),
the labels of the placed (confirmed / distinct), and seconds a photo. Run it alone on idle cores.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
from pyarrow import csv

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_track import CASES_3D, build_3d, truth_of  # noqa: E402

GTAUAV = [sys.executable, "-m", "gtauav_build.cli", "-q"]
CASES = {"village-no-heading": ("village", False, []), "village-gimbal": ("village", True, []),
         "village-sequence": ("village", True, ["--sequence", "--radius", 150]), "mixed-gimbal": ("mixed", True, [])}


def with_xmp(path: Path, fields: dict) -> None:
    """Put a DJI-style XMP packet (drone-dji fields) in its own APP1 segment right after the JPEG's SOI."""
    attrs = "\n   ".join(f'drone-dji:{k}="{v}"' for k, v in fields.items())
    packet = ('<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?>\n<x:xmpmeta xmlns:x="adobe:ns:meta/">\n'
              ' <rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">\n'
              '  <rdf:Description rdf:about="DJI Meta Data" xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/"\n'
              f'   {attrs}>\n  </rdf:Description>\n </rdf:RDF>\n</x:xmpmeta>\n<?xpacket end="w"?>').encode()
    payload = b"http://ns.adobe.com/xap/1.0/\x00" + packet
    data = path.read_bytes()
    path.write_bytes(data[:2] + b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload + data[2:])


def photos(video: Path, truth: Path, out: Path, every: int, gimbal: bool) -> dict[str, dict]:
    """Every ``every``-th frame of ``video`` as a JPEG with its XMP (written once); their truth rows by file name."""
    rows = {r["frame"]: r for r in csv.read_csv(truth).to_pylist()}
    out.mkdir(parents=True, exist_ok=True)
    cap, i, kept = cv2.VideoCapture(str(video)), 0, {}
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        if i % every == every // 2:
            name, r = f"f{i:04d}.jpg", rows[i]
            kept[name] = r
            if not (out / name).exists():
                cv2.imwrite(str(out / name), frame, [cv2.IMWRITE_JPEG_QUALITY, 92])
                fields = {"RelativeAltitude": f"+{r['alt']:.2f}"}
                if gimbal:
                    fields |= {"GimbalPitchDegree": f"{r['pitch']:+.2f}", "GimbalYawDegree": f"{r['yaw']:+.2f}",
                               "GimbalRollDegree": f"{r['roll']:+.2f}"}
                with_xmp(out / name, fields)
        i += 1
    return kept


def measure(index: Path, folder: Path, truth: dict[str, dict], out: Path, matcher: str, extra: list) -> dict:
    t0 = time.perf_counter()
    args = ["locate", index, folder, "--out", out, "--matcher", matcher, "--top-k", 10, "--overwrite", *extra]
    done = subprocess.run([*GTAUAV, *map(str, args)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if done.returncode and not (out / "summary.json").exists():  # exit 1 with its fixes written: none was placed
        raise SystemExit(f"locate failed on {folder} with {matcher} (exit {done.returncode})")
    wall = time.perf_counter() - t0
    fixes = pq.read_table(out / "fixes.parquet").to_pylist()
    placed = [f for f in fixes if f["localized"]]
    err = np.array([np.hypot(f["x"] - truth[Path(f["image"]).name]["x"], f["y"] - truth[Path(f["image"]).name]["y"])
                    for f in placed])
    summary = json.loads((out / "summary.json").read_text())
    return {"photos": len(fixes), "placed": len(placed), "within_5": int((err <= 5).sum()),
            "within_20": int((err <= 20).sum()), "wrong": int((err > 20).sum()),
            "wrong_m": [round(float(e)) for e in err[err > 20]],
            "ambiguous": summary.get("refused_as_ambiguous", 0), "labels": summary.get("by_confidence", {}),
            "s_per_photo": wall / max(len(fixes), 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("bench-track"), help="bench_track.py's folder (shared)")
    ap.add_argument("--matchers", default="sift,xfeat,xfeat-lg")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--every", type=int, default=15, help="one photo every this many frames")
    ap.add_argument("--seconds-3d", type=float, default=60.0, help="the flights' length (as bench_track.py's)")
    a = ap.parse_args()
    print(f"{'case':<20} {'matcher':<10} {'photos':>6} {'placed':>6} {'<=5 m':>6} {'<=20 m':>6} {'>20 m':>6} "
          f"{'share':>6} {'ambig.':>6} {'conf/dist':>9} {'s/photo':>7}  wrong by (m)")
    for case in a.cases.split(","):
        name, gimbal, more = CASES[case]
        spec = CASES_3D[name]
        paths = build_3d(a.work / name, spec, a.seconds_3d)
        folder = a.work / name / ("photos-gimbal" if gimbal else "photos-no-heading")
        truth = photos(paths["flight"], truth_of(paths["flight"]), folder, a.every, gimbal)
        extra = ["--hfov", spec["hfov"], *more] + ([] if gimbal else ["--assume-nadir"])
        for matcher in a.matchers.split(","):
            out = a.work / name / "fixes" / f"{case}-{matcher}"
            r = measure(paths["index"], folder, truth, out, matcher, extra)
            share = f"{100 * r['wrong'] / r['placed']:.1f}%" if r["placed"] else "-"
            labels = f"{r['labels'].get('confirmed', 0)}/{r['labels'].get('distinct', 0)}"
            print(f"{case:<20} {matcher:<10} {r['photos']:>6} {r['placed']:>6} {r['within_5']:>6} {r['within_20']:>6} "
                  f"{r['wrong']:>6} {share:>6} {r['ambiguous']:>6} {labels:>9} {r['s_per_photo']:>7.2f}  "
                  f"{r['wrong_m']}", flush=True)


if __name__ == "__main__":
    main()
