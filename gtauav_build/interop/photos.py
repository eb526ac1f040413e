"""Poses from drone photos: position, attitude and camera from EXIF and the vendor's XMP.

Position: DJI's XMP (drone-dji:GpsLatitude, GpsLongitude or the misspelt
GpsLongtitude; RTK and enterprise models write them) or else the EXIF GPS IFD
(GPSLatitude/Ref, GPSLongitude/Ref as degrees-minutes-seconds rationals),
which is where consumer DJI models (Phantom 3/4, Mavic, Mini, Air) and most
other cameras keep it.

Height above the ground: drone-dji:RelativeAltitude is the height above the
*take-off point*: alt = RelativeAltitude - ground_elevation, with the ground's
height relative to take-off (0 by default: flat terrain). Without it, EXIF
GPSAltitude (GPSAltitudeRef 0 = above, 1 = below sea level) is a height above
sea level: alt = GPSAltitude - ground_elevation needs the ground's height above
sea level, so such a photo is refused unless --ground-elevation is given.

Attitude: drone-dji:GimbalPitchDegree, GimbalYawDegree, GimbalRollDegree,
already in the convention of docs/conventions.md. The yaw is the gimbal's (the
camera's heading); FlightYawDegree, the airframe's, is kept as flight_yaw.
Else Pix4D's camera namespace (http://pix4d.com/camera/1.0/: Yaw, Pitch, Roll,
written by senseFly, Parrot Sequoia, MicaSense and others), whose pitch is 0 at
nadir and 90 looking forward: pitch = Pitch - 90; yaw (top of a nadir image
towards north at 0, east at 90) and roll (right side down) are ours.

Camera (focal length in pixels, fx = fy), the first that the photo has:
1. drone-dji:CalibratedFocalLength: DJI's factory calibration, in pixels;
2. EXIF FocalLength (mm) x FocalPlaneXResolution (pixels per unit);
3. EXIF FocalLengthIn35mmFilm: the focal length a 36 x 24 mm frame would need
   for the same field of view *across its diagonal*, measured on the camera's
   native sensor. A photo of another aspect than the sensor is a crop of it:
   a wider photo (16:9 on a 4:3 sensor) spans the sensor's full width, a
   narrower one its full height. So fx = f35 * d / 43.27 mm, with d the native
   sensor's diagonal in the photo's pixels: hypot(W, W / a) for a photo wider
   than the sensor aspect a (long side / short side; 4:3 unless told),
   hypot(H * a, H) otherwise;
4. --hfov (and --vfov, else from hfov and the aspect).
The camera_source column says which.

--assume-nadir, for photos that record no attitude (older cameras, stripped
files): pitch -90, roll 0, and the yaw of the flight track at the photo (the
azimuth from the previous GPS fix to the next, photos in capture order:
EXIF DateTimeOriginal, else file name), 0 where there is no track;
attitude_source says which. A nadir camera on a drone flying a survey line
usually faces along it; `gtauav localize` then checks every heading
(heading_disagrees).

A photo that cannot give a pose is refused with its reason (missing tags, a
file that does not decode), never silently skipped; the good ones are still
written. With a dataset given, the written photos become its drone images:
hard links where the file system allows, else copies (never symbolic links,
which break when a folder moves).
"""

from __future__ import annotations

import math
import os
import re
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
from pyarrow import csv

from ..errors import DatasetError, InputError
from ..tables.atomic import atomic_path, refuse_outputs
from ..tables.images import check_decodable, require_regular
from ..tables.lock import writer_lock

XMP_FIELD = r'{p}:{name}\s*=\s*"([^"]*)"|<{p}:{name}>([^<]*)</{p}:{name}>'
DIAG_35MM = math.hypot(36.0, 24.0)
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".tif", ".tiff")
EXIF_IFD, GPS_IFD = 0x8769, 0x8825
FOCAL_LENGTH, FOCAL_35MM, FOCAL_PLANE_XRES, FOCAL_PLANE_UNIT = 37386, 41989, 41486, 41488
DATETIME_ORIGINAL = 36867
GPS_LAT_REF, GPS_LAT, GPS_LON_REF, GPS_LON, GPS_ALT_REF, GPS_ALT = 1, 2, 3, 4, 5, 6
UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # FocalPlaneResolutionUnit: inch, cm, mm, micrometre


@dataclass
class Photo:
    """What one photo's metadata says (None where a tag is absent)."""

    path: Path
    width: int
    height: int
    exif: dict
    gps: dict
    xmp: str


XMP_SCAN_BYTES = 1 << 20  # the XMP packet sits in an APP1 segment near the start (at most 64 KB after EXIF)


def _xmp(data: bytes) -> str:
    start = data.find(b"<x:xmpmeta")
    end = data.find(b"</x:xmpmeta>")
    if start < 0 or end < 0:
        return ""
    return data[start : end + 12].decode("utf-8", "replace")


def xmp_number(xmp: str, *names: str, prefix: str = "drone-dji") -> float | None:
    """The first of ``names`` under ``prefix`` (attribute or element form) as a number; None if absent or not one."""
    for name in names:
        m = re.search(XMP_FIELD.format(p=re.escape(prefix), name=name), xmp)
        if m:
            try:
                return float((m.group(1) or m.group(2) or "").strip())
            except ValueError:
                return None
    return None


PIX4D_CAMERA_NS = r"http://pix4d\.com/camera/1\.0/?"


def pix4d_attitude(xmp: str) -> dict | None:
    """(pitch, yaw, roll) in our convention from Pix4D's camera namespace, whatever its prefix; None if absent."""
    m = re.search(rf'xmlns:([\w.-]+)\s*=\s*"{PIX4D_CAMERA_NS}"', xmp)
    if not m:
        return None
    values = {name: xmp_number(xmp, name, prefix=m.group(1)) for name in ("Yaw", "Pitch", "Roll")}
    if any(v is None for v in values.values()):
        return None
    return {"pitch": values["Pitch"] - 90.0, "yaw": values["Yaw"], "roll": values["Roll"]}


def read_photo(path: Path) -> Photo:
    """A photo's size, EXIF (main and GPS IFDs) and XMP packet; a file that is not an image, or whose pixels
    do not decode (a truncated or corrupt JPEG, decoded here at 1/8 size), is an InputError."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    require_regular(path, "photo")  # a FIFO would block Pillow forever
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # the size check below is ours
            with Image.open(path) as im:
                w, h = im.size
                check_decodable(path, (w, h), str(im.format or ""), 8)
                exif = im.getexif()
                sub = dict(exif.get_ifd(EXIF_IFD)) if exif else {}
                gps = dict(exif.get_ifd(GPS_IFD)) if exif else {}
                im.draft("RGB", (max(1, w // 8), max(1, h // 8)))  # JPEG: decode reduced, just to know it decodes
                im.load()
        with open(path, "rb") as fh:
            data = fh.read(XMP_SCAN_BYTES)
    except (OSError, UnidentifiedImageError, Image.DecompressionBombError, SyntaxError, ValueError) as exc:
        raise InputError(f"{path}: not a readable image ({type(exc).__name__}: {exc})") from exc
    return Photo(path, w, h, sub, gps, _xmp(data))


def _dms(value) -> float | None:
    """EXIF degrees, minutes, seconds (three rationals) -> decimal degrees."""
    try:
        d, m, s = (float(v) for v in value)
    except (TypeError, ValueError):
        return None
    return d + m / 60 + s / 3600


def _ref(value) -> str:
    return (value.decode("ascii", "replace") if isinstance(value, bytes) else str(value or "")).strip("\x00 ").upper()


def exif_position(gps: dict) -> tuple[float | None, float | None, float | None]:
    """(lat, lon, altitude above sea level) from the EXIF GPS IFD; None where absent."""
    lat, lon = _dms(gps.get(GPS_LAT)), _dms(gps.get(GPS_LON))
    if lat is not None and _ref(gps.get(GPS_LAT_REF)) == "S":
        lat = -lat
    if lon is not None and _ref(gps.get(GPS_LON_REF)) == "W":
        lon = -lon
    alt = gps.get(GPS_ALT)
    alt = None if alt is None else float(alt)
    ref = gps.get(GPS_ALT_REF)
    if alt is not None and (ref == 1 or ref == b"\x01"):
        alt = -alt
    return lat, lon, alt


def focal_from_35mm(f35: float, w: int, h: int, sensor_aspect: float) -> float:
    """Focal length in pixels from the 35 mm equivalent (module docstring, rule 3).

    Args:
        f35: the 35 mm equivalent focal length, mm.
        w, h: the image's size in pixels.
        sensor_aspect: the sensor's aspect ratio (the image may be a crop of it, e.g. 16:9 of 4:3).

    Returns:
        fx in pixels of this image.
    """
    long_side, short_side = max(w, h), min(w, h)
    if long_side / short_side >= sensor_aspect:  # as wide as the sensor or wider: spans its full width
        diag = math.hypot(long_side, long_side / sensor_aspect)
    else:  # narrower: spans its full height
        diag = math.hypot(short_side * sensor_aspect, short_side)
    return float(f35) * diag / DIAG_35MM


def camera(photo: Photo, hfov: float | None = None, vfov: float | None = None, sensor_aspect: float = 4 / 3):
    """A photo's field of view.

    Args:
        photo: the photo's metadata.
        hfov, vfov: degrees, given by the user (override the metadata).
        sensor_aspect: the sensor's aspect ratio, for the 35 mm rule.

    Returns:
        (hfov, vfov, what they came from), degrees.

    Raises:
        InputError: nothing gives the focal length.
    """
    w, h = photo.width, photo.height
    fx, source = xmp_number(photo.xmp, "CalibratedFocalLength"), "xmp CalibratedFocalLength"
    if not fx or fx <= 0:
        f, xres, unit = (photo.exif.get(k) for k in (FOCAL_LENGTH, FOCAL_PLANE_XRES, FOCAL_PLANE_UNIT))
        fx, source = None, None
        if f and xres and unit in UNIT_MM and float(f) > 0 and float(xres) > 0:
            fx, source = float(f) * float(xres) / UNIT_MM[unit], "exif FocalLength and FocalPlaneXResolution"
        elif photo.exif.get(FOCAL_35MM):
            fx = focal_from_35mm(photo.exif[FOCAL_35MM], w, h, sensor_aspect)
            source = f"exif FocalLengthIn35mmFilm ({_aspect_name(sensor_aspect)} sensor)"
    if fx:
        return math.degrees(2 * math.atan(w / (2 * fx))), math.degrees(2 * math.atan(h / (2 * fx))), source
    if hfov is None:
        raise InputError(f"{photo.path}: no focal length (XMP CalibratedFocalLength, EXIF FocalLength with "
                         "FocalPlaneXResolution, or FocalLengthIn35mmFilm); give --hfov")
    if vfov is None:
        vfov = math.degrees(2 * math.atan(math.tan(math.radians(hfov) / 2) * h / w))
    return hfov, vfov, "--hfov/--vfov"


def _aspect_name(a: float) -> str:
    for name, value in (("4:3", 4 / 3), ("3:2", 1.5), ("16:9", 16 / 9), ("1:1", 1.0)):
        if abs(a - value) < 1e-6:
            return name
    return f"{a:.3f}:1"


def photo_height(photo: Photo, ground_elevation: float | None,
                 datums: bool = False) -> tuple[float | None, str | None, str | None]:
    """A photo's height from its tags.

    Args:
        photo: the photo's metadata.
        ground_elevation: the ground's height in the altitude's reference (None: 0 for RelativeAltitude).
        datums: keep the height as measured, for a DEM to place (docs/terrain.md).

    Returns:
        (height, its reference, None), or (None, None, the problem): above the ground, or with ``datums`` as
        measured, its reference "takeoff" (DJI's RelativeAltitude) or "asl" (EXIF GPSAltitude).
    """
    rel = xmp_number(photo.xmp, "RelativeAltitude")
    msl = exif_position(photo.gps)[2]
    if datums:
        if rel is None and msl is None:
            return None, None, "no height (neither DJI XMP RelativeAltitude nor EXIF GPSAltitude)"
        return (rel, "takeoff", None) if rel is not None else (msl, "asl", None)
    if rel is not None:
        return rel - (ground_elevation or 0.0), ("take-off point" if not ground_elevation else
                                                 f"take-off point minus ground elevation {ground_elevation:g} m"), None
    if msl is None:
        return None, None, "no height (neither DJI XMP RelativeAltitude nor EXIF GPSAltitude)"
    if ground_elevation is None:
        return None, None, (f"only EXIF GPSAltitude ({msl:.1f} m above sea level); give --ground-elevation, "
                            "the ground's height above sea level in metres")
    return msl - ground_elevation, f"sea level minus ground elevation {ground_elevation:g} m", None


def photo_attitude(photo: Photo, assume_nadir: bool = False) -> tuple[dict | None, str | None, str | None]:
    """(pitch, yaw, roll; their source; the problem when there are none): DJI gimbal, else Pix4D's camera
    namespace, else with ``assume_nadir`` straight down (yaw NaN: filled in from the track, or unknown)."""
    xmp = photo.xmp
    angles = {k: xmp_number(xmp, f"Gimbal{k.capitalize()}Degree") for k in ("pitch", "yaw", "roll")}
    missing = [f"drone-dji:Gimbal{k.capitalize()}Degree" for k, v in angles.items() if v is None]
    if not missing:
        return angles, "xmp drone-dji gimbal", None
    if (pix4d := pix4d_attitude(xmp)) is not None:
        return pix4d, "xmp pix4d camera", None
    if assume_nadir:
        return {"pitch": -90.0, "roll": 0.0, "yaw": np.nan}, "assumed nadir", None
    return None, None, (f"no camera attitude ({', '.join(missing)} missing, and no Pix4D Camera:Yaw/Pitch/Roll"
                        f"{'' if xmp else '; the photo has no XMP'}; --assume-nadir takes it as looking straight down)")


def photo_pose(photo: Photo, ground_elevation: float | None, hfov, vfov, sensor_aspect,
               assume_nadir: bool = False, datums: bool = False) -> dict:
    """One pose row of a photo.

    Args:
        photo: the photo's metadata.
        ground_elevation: the ground's height above the altitude's datum (None: the metadata's relative altitude).
        hfov, vfov: degrees given by the user, or None.
        sensor_aspect: the sensor's aspect ratio.
        assume_nadir: a photo without attitude looks straight down (its yaw is filled in from the flight track
            later: NaN here).
        datums: keep the altitude as measured and say what from (alt_reference "takeoff" or "asl").

    Returns:
        The row: lat, lon, alt, roll, pitch, yaw, flight_yaw, hfov, vfov, width, height, and where the altitude,
        position, attitude and camera came from.

    Raises:
        InputError: naming the photo and everything it lacks.
    """
    xmp, problems = photo.xmp, []
    lat, lon = xmp_number(xmp, "GpsLatitude", "Latitude"), xmp_number(xmp, "GpsLongitude", "GpsLongtitude", "Longitude")
    position = "xmp"
    if lat is None or lon is None:
        lat, lon, _ = exif_position(photo.gps)
        position = "exif gps"
    if lat is None or lon is None:
        problems.append("no GPS position (neither EXIF GPSLatitude/GPSLongitude nor DJI XMP GpsLatitude/GpsLongitude)")
    alt, reference, problem = photo_height(photo, ground_elevation, datums)
    angles, attitude, problem2 = photo_attitude(photo, assume_nadir)
    problems += [p for p in (problem, problem2) if p]
    try:
        h_fov, v_fov, source = camera(photo, hfov, vfov, sensor_aspect)
    except InputError as exc:
        problems.append(str(exc).split(": ", 1)[1])
    if problems:
        raise InputError(f"{photo.path}: " + "; ".join(problems))
    flight_yaw = xmp_number(xmp, "FlightYawDegree")
    return {"lat": lat, "lon": lon, "alt": alt, "roll": angles["roll"], "pitch": angles["pitch"],
            "yaw": angles["yaw"], "flight_yaw": np.nan if flight_yaw is None else flight_yaw,
            "hfov": h_fov, "vfov": v_fov, "width": photo.width, "height": photo.height,
            "alt_reference": reference, "position_source": position, "attitude_source": attitude,
            "camera_source": source}


def capture_time(photo: Photo) -> str:
    """EXIF DateTimeOriginal ('YYYY:MM:DD HH:MM:SS', sorts as text), '' when absent."""
    value = photo.exif.get(DATETIME_ORIGINAL)
    return value.decode("ascii", "replace") if isinstance(value, bytes) else str(value or "")


def track_yaws(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """Azimuth (degrees clockwise from true north, [0, 360)) of the track through each fix: from the
    previous fix to the next (one-sided at the ends); NaN where the drone did not move (under 0.5 m)."""
    from pyproj import Geod

    n = len(lat)
    out = np.full(n, np.nan)
    if n < 2:
        return out
    before = np.r_[0, np.arange(n - 1)]
    after = np.r_[np.arange(1, n), n - 1]
    az, _, dist = Geod(ellps="WGS84").inv(lon[before], lat[before], lon[after], lat[after])
    moved = np.asarray(dist) > 0.5
    out[moved] = np.mod(np.asarray(az)[moved], 360.0)
    return out


def _fill_track_yaws(rows: list[dict]) -> None:
    """Yaws of the assumed-nadir rows from the flight track (rows in capture order); 0 where there is none.
    The grid-north yaw differs from true north by the meridian convergence (under 2 degrees inside a UTM
    zone), well inside the 30 degrees at which localize calls a heading wrong."""
    todo = [r for r in rows if r["attitude_source"] == "assumed nadir"]
    if not todo:
        return
    track = track_yaws(np.array([r["lat"] for r in rows]), np.array([r["lon"] for r in rows]))
    for r, yaw in zip(rows, track):
        if r["attitude_source"] != "assumed nadir":
            continue
        r["yaw"] = 0.0 if np.isnan(yaw) else float(yaw)
        r["attitude_source"] = "assumed nadir, yaw from the flight track" if np.isfinite(yaw) else "assumed nadir, yaw 0"


COLUMNS = ("image", "lat", "lon", "alt", "roll", "pitch", "yaw", "flight_yaw", "hfov", "vfov", "width", "height",
           "alt_reference", "position_source", "attitude_source", "camera_source")


def find_photos(folder: Path, recursive: bool = False) -> list[Path]:
    """The photos in ``folder`` (their subfolders too with ``recursive``), sorted; none is an InputError."""
    folder = Path(folder)
    found = folder.rglob("*") if recursive else folder.iterdir()
    # not only regular files: a FIFO or device named like a photo is listed, so that read_photo refuses it by name
    files = sorted(p for p in found if p.suffix.lower() in PHOTO_SUFFIXES and not p.is_dir())
    if not files:
        hint = "" if recursive else " (add --recursive to look in subfolders)"
        raise InputError(f"{folder}: no JPEG or TIFF photos{hint}")
    return files


def poses_from_images(folder: Path, ground_elevation: float | None = None, hfov: float | None = None,
                      vfov: float | None = None, sensor_aspect: float = 4 / 3, recursive: bool = False,
                      assume_nadir: bool = False, takeoff: tuple[float, float] | None = None
                      ) -> tuple[dict[str, list], list[dict]]:
    """Pose rows of a folder of photos (GPS and attitude from EXIF / XMP).

    Args:
        folder: the photos.
        ground_elevation, hfov, vfov, sensor_aspect, assume_nadir: as :func:`photo_pose`.
        recursive: look in subfolders too.
        takeoff: (lat, lon) of the take-off point: each altitude is kept as measured, with an alt_ref column
            (takeoff for RelativeAltitude, asl for GPSAltitude) and takeoff_lat, takeoff_lon, so that `pair --dem`
            and `render --dem` place it on the terrain.

    Returns:
        (pose columns, refusals): one row per usable photo, in capture order (EXIF DateTimeOriginal, then name),
        image names relative to ``folder``; each refusal names the image and why.
    """
    folder = Path(folder)
    found, refused = [], []
    for path in find_photos(folder, recursive):
        name = path.relative_to(folder).as_posix()
        try:
            photo = read_photo(path)
            row = photo_pose(photo, ground_elevation, hfov, vfov, sensor_aspect, assume_nadir, takeoff is not None)
        except InputError as exc:
            refused.append({"image": name, "reason": str(exc)})
            continue
        found.append((capture_time(photo), name, {"image": name, **row}))
    rows = [r for _, _, r in sorted(found, key=lambda f: (f[0], f[1]))]
    _fill_track_yaws(rows)
    cols = {k: [r[k] for r in rows] for k in COLUMNS}
    if takeoff is not None:
        cols |= {"alt_ref": list(cols["alt_reference"]), "takeoff_lat": [float(takeoff[0])] * len(rows),
                 "takeoff_lon": [float(takeoff[1])] * len(rows)}
    return cols, refused


def link_photos(folder: Path, names: list[str], dataset: Path, overwrite: bool = False) -> dict[str, int]:
    """Make photos the drone images of a dataset: a hard link where the file system allows, else a copy.

    Args:
        folder: where the photos are.
        names: their names, relative to ``folder``.
        dataset: the dataset.
        overwrite: replace a different file already there (the same file, one inode or equal bytes, is kept).

    Returns:
        Counts of linked, copied and kept photos.

    Raises:
        DatasetError: a different file is in the way and ``overwrite`` is not given.
    """
    with writer_lock(dataset, "poses from-images --dataset"):
        return _link_photos(Path(folder), names, Path(dataset) / "drone" / "images", overwrite)


def _link_photos(folder: Path, names: list[str], images: Path, overwrite: bool) -> dict[str, int]:
    images.mkdir(parents=True, exist_ok=True)
    clash = []
    for name in names:
        src, dst = Path(folder) / name, images / name
        if dst.exists() and not _same_file(src, dst):
            clash.append(str(dst))
    if clash and not overwrite:
        raise DatasetError(f"{len(clash)} drone image(s) already in {images} differ from the photos, e.g. "
                           f"{', '.join(clash[:3])}; pass --overwrite to replace them")
    counts = {"linked": 0, "copied": 0, "kept": 0}
    for name in names:
        src, dst = Path(folder) / name, images / name
        if dst.exists() and _same_file(src, dst):
            counts["kept"] += 1
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(dst) as tmp:
            try:
                os.link(src, tmp)
                counts["linked"] += 1
            except OSError:  # another file system, or one without hard links
                shutil.copyfile(src, tmp)
                counts["copied"] += 1
    return counts


def _same_file(a: Path, b: Path) -> bool:
    if os.path.samefile(a, b):
        return True
    if a.stat().st_size != b.stat().st_size:
        return False
    with open(a, "rb") as fa, open(b, "rb") as fb:
        while True:
            x, y = fa.read(1 << 20), fb.read(1 << 20)
            if x != y:
                return False
            if not x:
                return True


def write_poses_from_images(folder: Path, out: Path, overwrite: bool = False, dataset: Path | None = None,
                            **kwargs) -> dict:
    """`gtauav poses from-images`: the pose CSV of a folder of photos.

    Args:
        folder: the photos.
        out: the pose CSV; refused photos go to OUT's stem + .rejects.csv (image, reason).
        overwrite: replace existing outputs.
        dataset: when given, the written photos become its drone images (:func:`link_photos`).
        **kwargs: :func:`poses_from_images`' options.

    Returns:
        What was written: rows, refusals, files and link counts.
    """
    out = Path(out)
    rejects = out.with_name(out.stem + ".rejects.csv")
    refuse_outputs((out, rejects), (), overwrite)
    cols, refused = poses_from_images(folder, **kwargs)
    linked = link_photos(folder, cols["image"], dataset, overwrite) if dataset is not None and cols["image"] else None
    rejects.unlink(missing_ok=True)
    if refused:
        with atomic_path(rejects) as tmp:
            csv.write_csv(pa.table({k: [r[k] for r in refused] for k in ("image", "reason")}), tmp)
    if cols["image"]:
        with atomic_path(out) as tmp:
            csv.write_csv(pa.table(cols), tmp)
    return {"written": len(cols["image"]), "refused": refused, "out": out, "rejects": rejects, "linked": linked,
            "relative_altitude": any(r.startswith("take-off point") for r in cols["alt_reference"]),
            "assumed_nadir": sum(a.startswith("assumed nadir") for a in cols["attitude_source"])}
