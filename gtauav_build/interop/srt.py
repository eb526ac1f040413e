"""DJI video telemetry: the subtitle (.SRT) file a DJI drone writes beside each video.

Each subtitle is one telemetry record: its index, a time code (start --> end), then the
drone's text. DJI has written three families of text over the years (docs/video.md):

- **bracketed** (Mavic 3, Mini 3 / 4, Air 2S, Matrice 30 / 300): a date-time line, then
  ``[key: value]`` groups, e.g. ``[latitude: 46.518234] [longitude: 6.632145]
  [rel_alt: 85.300 abs_alt: 512.421]``. Some firmware spells ``longtitude``, some writes
  one ``altitude`` (kept as written: its datum is not stated), enterprise models add
  ``gb_yaw``/``gb_pitch``/``gb_roll``. Latitude and longitude are named: no ambiguity.
  ``focal_len`` is the 35 mm equivalent in mm, written ``24.00``; some firmware writes tenths
  with no decimal point (``240``): a whole number of 100 or more is read as tenths.
- **comma** (Phantom 4, Mavic Mini): one line ``F/2.8, SS 1000, ISO 100, EV 0, GPS (lon,
  lat, satellites), D 24.12m, H 85.80m, H.S 0.00m/s, V.S 0.00m/s, F.PRY (p°, r°, y°),
  G.PRY (p°, r°, y°)``: H is the height above the home point, F.PRY the airframe's and G.PRY
  the gimbal's pitch, roll and yaw.
- **mavic-pro** (Mavic Pro, Phantom 3 / 4 of 2016-17): ``HOME(lon,lat) 2017.07.29 15:18:50``,
  ``GPS(lon,lat,satellites) BAROMETER:12.3`` (or ``Hb:12.3``): the barometric height above home.

GPS(...) and HOME(...) put longitude first. Where a value cannot be a latitude (past 90) in
the second place, the file wrote latitude first and every record of it is read that way;
where both are under 90 (most of Europe, Africa, the Americas east of -90...) DJI's own order,
longitude first, stands (a file of another order cannot be told apart there).

The time of a record is its time code's start; a file without time codes takes the record's
date-time, counted from the first. Read tolerantly: a byte-order mark, Windows or old Mac
line ends, HTML font tags, missing blank lines between subtitles, and several families in
one file (firmware changed, or files joined) are all fine. A record cut short (no position,
no time, a value that is not a number: a decimal comma is refused, not cut at the comma) is
refused with its subtitle index and the others are kept, as is a record whose camera cannot be
(a focal length outside 8-1200 mm, a gimbal pitch past -120..+45 degrees); flagged records
(time going back, a position that jumps faster than a drone flies) are kept with a note, and
left out where a trajectory is needed.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np
import pyarrow as pa
from pyarrow import csv

from ..errors import InputError
from ..geo.crs import on_earth
from ..tables.atomic import atomic_path, refuse_outputs
from ..tables.images import require_regular

MAX_SRT_BYTES = 1 << 30  # a 4-hour 60 fps flight writes about 200 MB
MAX_SPEED = 40.0  # m/s: past any DJI drone's top speed (about 21 m/s; 27 for racing modes): a GPS glitch
EARTH_RADIUS = 6371008.8  # metres (the mean radius): distances between records only

COLUMNS = ("index", "time_s", "datetime", "lat", "lon", "rel_alt", "abs_alt", "altitude", "gimbal_pitch",
           "gimbal_roll", "gimbal_yaw", "drone_pitch", "drone_roll", "drone_yaw", "focal_len", "satellites",
           "format", "note")
TEXT = {"datetime", "format", "note"}

_TIMECODE = re.compile(r"^\s*(\d+):(\d{2}):(\d{2})[,.](\d{1,3})\s*-->\s*(\d+):(\d{2}):(\d{2})[,.](\d{1,3})")
_INDEX = re.compile(r"^\s*(\d+)\s*$")
_TAG = re.compile(r"<[^<>]*>")  # not [^>]: a long run of '<' would be rescanned from each one (quadratic)
_NUMBER = r"[-+]?\d+(?:\.\d+)?"
_BRACKET = re.compile(r"\[([^\[\]]*)\]")
# a key starts a word (the lookbehind: a long run of letters is not tried from each of them, which was quadratic);
# its value is the whole token up to a space, checked by _value: never a number cut short ("46,518234" is not 46)
_KEY_VALUE = re.compile(r"(?<![A-Za-z_])([A-Za-z_]+)\s*:\s*([^\s\[\]]+)")
_FLOAT = re.compile(r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?")
# 35 mm equivalents from a fisheye's 8 mm to past the Zenmuse H20's 23x zoom (556 mm): a lens; 0 or below is none
FOCAL_MM = (8.0, 1200.0)
# gimbal pitch, degrees: DJI's gimbals tilt from -90 (Mavic 3: -90 to +35) to -120 (Zenmuse H20: -120 to +30)
GIMBAL_PITCH = (-120.0, 45.0)
_DATETIME = re.compile(r"(\d{4})[-./](\d{1,2})[-./](\d{1,2})[ T](\d{1,2}):(\d{2}):(\d{2})(?:[.,](\d{1,6}))?")
_GPS = re.compile(rf"\bGPS\s*\(\s*({_NUMBER})\s*,\s*({_NUMBER})(?:\s*,\s*({_NUMBER}))?\s*\)")
_HOME = re.compile(rf"\bHOME\s*\(\s*({_NUMBER})\s*,\s*({_NUMBER})\s*\)")
_HEIGHT = re.compile(rf"(?:^|[\s,])H\s+({_NUMBER})\s*m\b")
_BARO = re.compile(rf"\b(?:BAROMETER|Hb)\s*:\s*({_NUMBER})")
_PRY = {"gimbal": re.compile(rf"\bG\.PRY\s*\(\s*({_NUMBER})°?\s*,\s*({_NUMBER})°?\s*,\s*({_NUMBER})°?\s*\)"),
        "drone": re.compile(rf"\bF\.PRY\s*\(\s*({_NUMBER})°?\s*,\s*({_NUMBER})°?\s*,\s*({_NUMBER})°?\s*\)")}
_BRACKET_KEYS = {"latitude": "lat", "longitude": "lon", "longtitude": "lon", "rel_alt": "rel_alt",
                 "abs_alt": "abs_alt", "altitude": "altitude", "focal_len": "focal_len", "gb_yaw": "gimbal_yaw",
                 "gb_pitch": "gimbal_pitch", "gb_roll": "gimbal_roll", "gimbal_yaw": "gimbal_yaw",
                 "gimbal_pitch": "gimbal_pitch", "gimbal_roll": "gimbal_roll"}


@dataclass
class Telemetry:
    """A telemetry file read: one row per usable record (COLUMNS), and the records refused."""

    source: Path
    rows: list[dict] = field(default_factory=list)
    refused: list[tuple[int, str]] = field(default_factory=list)  # (subtitle index, reason)

    def column(self, name: str) -> np.ndarray:
        """A column as floats (NaN where a record does not give it) or, for text, objects."""
        if name in TEXT:
            return np.array([r.get(name) for r in self.rows], dtype=object)
        return np.array([np.nan if r.get(name) is None else float(r[name]) for r in self.rows], np.float64)

    def usable(self) -> "Telemetry":
        """The records with no note (time in order, no jump): what a trajectory is built from."""
        return Telemetry(self.source, [r for r in self.rows if not r.get("note")], self.refused)


def read_srt(path: Path) -> Telemetry:
    """A DJI subtitle file's telemetry (module docstring); an InputError naming the file when no record is
    usable."""
    path = Path(path)
    require_regular(path, "subtitle file")
    size = path.stat().st_size
    if size > MAX_SRT_BYTES:
        raise InputError(f"{path}: {size / 1e6:.0f} MB, more than any flight's subtitles; is it an SRT file?")
    raw = path.read_bytes()
    if b"\0" in raw[:4096]:
        raise InputError(f"{path}: binary data, not a subtitle file (a DJI video's .SRT is text)")
    tel = parse_srt(raw.decode("utf-8-sig", errors="replace"), path)
    if not tel.rows:
        first = f"; e.g. subtitle {tel.refused[0][0]}: {tel.refused[0][1]}" if tel.refused else ""
        raise InputError(f"{path}: no usable telemetry record ({len(tel.refused)} refused{first}); give the .SRT "
                         "file a DJI drone wrote beside its video")
    return tel


def parse_srt(text: str, source: Path) -> Telemetry:
    """The telemetry of a subtitle file's text (see :func:`read_srt`)."""
    tel = Telemetry(Path(source))
    blocks = _blocks(text)
    swap = _latitude_first(blocks)
    t0 = None
    for n, (index, timecode, body) in enumerate(blocks):
        index = index if index is not None else n + 1
        row, why = _record(body, swap)
        if row is None:
            tel.refused.append((index, why))
            continue
        if timecode is not None:
            row["time_s"] = timecode
        elif row.get("datetime"):
            when = datetime.fromisoformat(row["datetime"])
            t0 = when if t0 is None else t0
            row["time_s"] = (when - t0).total_seconds()
        else:
            tel.refused.append((index, "no time code and no date-time: the record cannot be placed in time"))
            continue
        row["index"] = index
        tel.rows.append(row)
    _flag(tel.rows)
    return tel


def _blocks(text: str) -> list[tuple[int | None, float | None, str]]:
    """(index, start time in s, text) per subtitle: split at blank lines and at an index line followed by a
    time code (some writers leave the blank line out)."""
    lines = re.split(r"\r\n|\r|\n", text.removeprefix("\ufeff"))
    blocks, cur = [], []
    for i, line in enumerate(lines):
        starts = _INDEX.match(line) and i + 1 < len(lines) and _TIMECODE.match(lines[i + 1])
        if (not line.strip() or starts) and cur:
            blocks.append(cur)
            cur = []
        if line.strip():
            cur.append(line)
    if cur:
        blocks.append(cur)
    out = []
    for b in blocks:
        index = int(_INDEX.match(b[0]).group(1)) if _INDEX.match(b[0]) and len(b) > 1 else None
        rest = b[1:] if index is not None else b
        timecode = None
        if rest and (m := _TIMECODE.match(rest[0])):
            h, mi, s, ms = m.groups()[:4]
            timecode = int(h) * 3600 + int(mi) * 60 + int(s) + int(ms.ljust(3, "0")) / 1000
            rest = rest[1:]
        out.append((index, timecode, _TAG.sub(" ", "\n".join(rest))))
    return out


def _latitude_first(blocks) -> bool:
    """Whether the file's GPS(...) / HOME(...) put latitude first: only when a second value cannot be a
    latitude (past 90) in some record (see the module docstring)."""
    for _, _, body in blocks:
        for m in (*_GPS.finditer(body), *_HOME.finditer(body)):
            a, b = float(m.group(1)), float(m.group(2))
            if abs(b) > 90 >= abs(a):
                return True
            if abs(a) > 90 >= abs(b):
                return False
    return False


def _record(body: str, latitude_first: bool) -> tuple[dict | None, str | None]:
    """One subtitle's values (None and why when it gives no position)."""
    row: dict = {}
    if (m := _DATETIME.search(body)) is not None:
        y, mo, d, h, mi, s = (int(v) for v in m.groups()[:6])
        frac = (m.group(7) or "0").ljust(6, "0")[:6]
        try:
            row["datetime"] = datetime(y, mo, d, h, mi, s, int(frac)).isoformat(timespec="milliseconds")
        except ValueError:
            return None, f"date-time {m.group(0)!r} is not a date"
    brackets = _BRACKET.findall(body)
    if brackets:
        row["format"] = "bracketed"
        for group in brackets:
            for key, value in _KEY_VALUE.findall(group):
                name = _BRACKET_KEYS.get(key.lower())
                if name is None or "/" in value:  # a ratio (shutter 1/1000, fnum) is not a value read here
                    continue
                number, why = _value(key, value)
                if why:
                    return None, why
                row[name] = number
        if "focal_len" in row and row["focal_len"] >= 100 and float(row["focal_len"]).is_integer() \
                and "." not in _raw_value(body, "focal_len"):
            row["focal_len"] /= 10.0  # tenths of a millimetre (Air 2S, Mini 2 firmware)
    if (m := _GPS.search(body)) is not None:
        a, b = float(m.group(1)), float(m.group(2))
        row["lat"], row["lon"] = (a, b) if latitude_first else (b, a)
        if m.group(3) is not None:
            row["satellites"] = float(m.group(3))
        row.setdefault("format", "mavic-pro" if _HOME.search(body) or _BARO.search(body) else "comma")
        if (h := _HEIGHT.search(body)) is not None:
            row["rel_alt"] = float(h.group(1))
        elif (h := _BARO.search(body)) is not None:
            row["rel_alt"] = float(h.group(1))
        for who, pattern in _PRY.items():
            if (p := pattern.search(body)) is not None:
                row[f"{who}_pitch"], row[f"{who}_roll"], row[f"{who}_yaw"] = (float(v) for v in p.groups())
    if (why := _impossible(row)) is not None:
        return None, why
    missing = [k for k in ("lat", "lon") if k not in row]
    if missing:
        cut = " (cut short)" if body.rstrip().endswith((":", ",", "(")) or body.count("[") != body.count("]") else ""
        return None, f"no {' and no '.join({'lat': 'latitude', 'lon': 'longitude'}[k] for k in missing)}{cut}"
    if not on_earth(row["lat"], row["lon"]):
        return None, f"latitude {row['lat']}, longitude {row['lon']} are not on the Earth"
    if row["lat"] == 0 and row["lon"] == 0:
        return None, "position 0, 0: the drone had no GPS fix yet"
    return row, None


def _value(key: str, token: str) -> tuple[float | None, str | None]:
    """A bracketed value read whole, or why not: a decimal comma or any other trailing text is refused, never cut
    to the number before it."""
    if _FLOAT.fullmatch(token):
        return float(token), None
    if re.fullmatch(r"[-+]?\d+,\d+", token):
        return None, f"{key} {token!r}: a decimal comma (write the file's numbers with a point: {token.replace(',', '.')})"
    return None, f"{key} {token!r} is not a number"


def _impossible(row: dict) -> str | None:
    """Why a record's camera values cannot be a camera's (module constants FOCAL_MM, GIMBAL_PITCH), or None."""
    f = row.get("focal_len")
    if f is not None and not FOCAL_MM[0] <= f <= FOCAL_MM[1]:
        return f"focal_len {f:g} mm is no lens (a 35 mm equivalent lies within {FOCAL_MM[0]:g}-{FOCAL_MM[1]:g} mm): a corrupt record"
    p = row.get("gimbal_pitch")
    if p is not None and not GIMBAL_PITCH[0] <= p <= GIMBAL_PITCH[1]:
        return (f"gimbal pitch {p:g} degrees is past any DJI gimbal's tilt ({GIMBAL_PITCH[0]:g} to "
                f"{GIMBAL_PITCH[1]:+g}): a corrupt record")
    for k in ("gimbal_roll", "gimbal_yaw", "drone_pitch", "drone_roll", "drone_yaw"):
        if row.get(k) is not None and not -360.0 <= row[k] <= 360.0:
            return f"{k.replace('_', ' ')} {row[k]:g} degrees is not an angle a drone writes"
    return None


def _raw_value(body: str, key: str) -> str:
    m = re.search(rf"{key}\s*:\s*({_NUMBER})", body)
    return m.group(1) if m else ""


def _flag(rows: list[dict]) -> None:
    """Note the records whose time does not move on, or whose position jumps faster than MAX_SPEED from the
    last good one (they stay, with the note; a trajectory leaves them out)."""
    last = None
    for r in rows:
        if last is not None:
            dt = r["time_s"] - last["time_s"]
            if dt <= 0:
                r["note"] = f"time goes back (from {last['time_s']:.3f} s at subtitle {last['index']})"
                continue
            d = ground_distance(last["lat"], last["lon"], r["lat"], r["lon"])
            if d > MAX_SPEED * dt + 5.0:  # 5 m: DJI's positions have 5 or 6 decimals
                r["note"] = (f"position jumps {d:.0f} m in {dt:.3f} s from subtitle {last['index']} (faster than "
                             f"{MAX_SPEED:.0f} m/s: a GPS glitch)")
                continue
        last = r


def ground_distance(lat1, lon1, lat2, lon2):
    """Great-circle distance in metres (haversine on the mean sphere; errors of 0.5% do not matter here).

    Args:
        lat1, lon1: the first point(s), degrees.
        lat2, lon2: the second point(s), degrees.

    Returns:
        Metres, as a float or an array.
    """
    p1, p2 = np.radians(lat1), np.radians(lat2)
    a = np.sin((p2 - p1) / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(np.radians(lon2 - lon1) / 2) ** 2
    return 2 * EARTH_RADIUS * np.arcsin(np.sqrt(np.minimum(1.0, a)))


def write_telemetry(tel: Telemetry, out: Path, overwrite: bool = False) -> Path | None:
    """Write the telemetry as CSV.

    Args:
        tel: what :func:`read_srt` read.
        out: the CSV (COLUMNS; empty where a record does not give a value).
        overwrite: replace an existing file.

    Returns:
        OUT's stem + .rejects.csv (index, reason) when records were refused, else None.
    """
    out = Path(out)
    rejects = out.with_name(out.stem + ".rejects.csv")
    refuse_outputs((out, rejects), (tel.source,), overwrite)  # a stale rejects file is the user's until --overwrite
    types = {c: pa.string() if c in TEXT else pa.float64() for c in COLUMNS}
    types["index"] = pa.int64()
    table = pa.table({c: pa.array([r.get(c) for r in tel.rows], type=types[c]) for c in COLUMNS})
    with atomic_path(out) as tmp:
        csv.write_csv(table, tmp)
    rejects.unlink(missing_ok=True)  # with --overwrite: this run's rejects, or none
    if not tel.refused:
        return None
    with atomic_path(rejects) as tmp:
        csv.write_csv(pa.table({"index": [i for i, _ in tel.refused], "reason": [w for _, w in tel.refused]}), tmp)
    return rejects


def unwrap_degrees(angles: np.ndarray) -> np.ndarray:
    """Angles in degrees made continuous across +-180 (NaN kept), for interpolation."""
    a = np.asarray(angles, np.float64).copy()
    ok = np.isfinite(a)
    a[ok] = np.degrees(np.unwrap(np.radians(a[ok])))
    return a


def wrap_degrees(angles: np.ndarray) -> np.ndarray:
    """Angles in degrees into (-180, 180]."""
    a = np.asarray(angles, np.float64)
    return np.where(np.isfinite(a), 0.0 - ((-a + 180.0) % 360.0 - 180.0), a) + 0.0  # + 0.0: no -0

