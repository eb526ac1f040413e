"""`gtauav poses from-images` on photos built the way cameras write them.

Consumer DJI models (Phantom 3/4, Mavic, Mini, Air) keep the position in the
EXIF GPS IFD (degrees, minutes, seconds as rationals, with N/S and E/W refs)
and the altitudes and gimbal angles in an XMP packet (drone-dji namespace,
attribute form, rdf:about="DJI Meta Data") in its own APP1 segment. RTK and
enterprise models add drone-dji:GpsLatitude/GpsLongitude (with DJI's
misspelling GpsLongtitude) and CalibratedFocalLength. 16:9 photos are crops
of a 4:3 sensor's full width.
"""

import math
import os

import numpy as np
import pytest
from PIL import Image
from PIL.TiffImagePlugin import IFDRational as R
from pyarrow import csv

from gtauav_build.interop.photos import focal_from_35mm

from .conftest import invoke


def dms(deg: float):
    d = int(deg)
    m = int((deg - d) * 60)
    s = (deg - d - m / 60) * 3600
    return (R(d), R(m), R(round(s * 10000), 10000))


def write_photo(path, size, *, gps=None, camera=None, xmp=None, model="FC300S", pixels=None):
    """A JPEG with EXIF written by Pillow and a DJI-style XMP packet in its own APP1 segment.

    gps: (lat, lon, msl altitude) -> GPS IFD; camera: EXIF tag -> value; xmp: drone-dji field -> text;
    pixels: RGB content (a flat grey image by default)."""
    im = Image.fromarray(np.full((size[1], size[0], 3), 110, np.uint8) if pixels is None else pixels)
    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = "DJI", model  # Make, Model
    if camera:
        sub = exif.get_ifd(0x8769)
        for tag, value in camera.items():
            sub[tag] = value
    if gps:
        lat, lon, alt = gps
        g = exif.get_ifd(0x8825)
        g[0] = b"\x02\x03\x00\x00"  # GPSVersionID 2.3.0.0
        g[1], g[2] = ("N" if lat >= 0 else "S"), dms(abs(lat))
        g[3], g[4] = ("E" if lon >= 0 else "W"), dms(abs(lon))
        g[5], g[6] = (b"\x00" if alt >= 0 else b"\x01"), R(round(abs(alt) * 1000), 1000)
    im.save(path, "JPEG", exif=exif.tobytes(), quality=80)
    if xmp:
        attrs = "\n   ".join(f'drone-dji:{k}="{v}"' for k, v in xmp.items())
        packet = ('<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?>\n'
                  '<x:xmpmeta xmlns:x="adobe:ns:meta/">\n <rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">\n'
                  '  <rdf:Description rdf:about="DJI Meta Data"\n   xmlns:tiff="http://ns.adobe.com/tiff/1.0/"\n'
                  '   xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/"\n'
                  f'   tiff:Make="DJI" tiff:Model="{model}"\n   {attrs}>\n  </rdf:Description>\n </rdf:RDF>\n'
                  '</x:xmpmeta>\n<?xpacket end="w"?>').encode("utf-8")
        payload = b"http://ns.adobe.com/xap/1.0/\x00" + packet
        data = path.read_bytes()
        seg = b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload
        # after SOI and the EXIF APP1, as cameras order them
        exif_len = int.from_bytes(data[4:6], "big") if data[2:4] == b"\xff\xe1" else 0
        cut = 4 + exif_len if exif_len else 2
        path.write_bytes(data[:cut] + seg + data[cut:])
    return path


GIMBAL = {"AbsoluteAltitude": "+152.34", "RelativeAltitude": "+120.50", "GimbalRollDegree": "+0.00",
          "GimbalYawDegree": "-135.40", "GimbalPitchDegree": "-89.90", "FlightRollDegree": "+1.20",
          "FlightYawDegree": "-131.00", "FlightPitchDegree": "-3.10"}


def rows(path):
    return {r["image"]: r for r in csv.read_csv(path).to_pylist()}


def test_consumer_dji_16x9_gps_in_exif(tmp_path):
    """Phantom 3 (FC300S) 16:9 photo: GPS only in EXIF, 3.61 mm, 35 mm equivalent 20 mm."""
    folder = tmp_path / "flight"
    folder.mkdir()
    write_photo(folder / "DJI_0001.JPG", (4000, 2250), gps=(-33.8688, 151.2093, 152.34),
                camera={37386: R(361, 100), 41989: 20}, xmp=GIMBAL)
    r = invoke("poses", "from-images", folder, "--out", tmp_path / "poses.csv", "--ground-elevation", "20.5")
    assert r.exit_code == 0, r.output
    row = rows(tmp_path / "poses.csv")["DJI_0001.JPG"]
    assert row["lat"] == pytest.approx(-33.8688, abs=1e-7) and row["lon"] == pytest.approx(151.2093, abs=1e-7)
    assert row["position_source"] == "exif gps"
    assert row["alt"] == pytest.approx(100.0) and "ground elevation 20.5" in row["alt_reference"]
    assert (row["pitch"], row["yaw"], row["roll"], row["flight_yaw"]) == (-89.9, -135.4, 0.0, -131.0)
    # the 35 mm equivalent is of the 4:3 sensor's diagonal: 5000 px here, so fx = 20 * 5000 / 43.27 = 2311 px,
    # within 1.3% of the FC300S spec (1/2.3" sensor, 6.17 mm wide, 3.61 mm lens: 3.61 / 6.17 * 4000 = 2340 px);
    # the 16:9 crop's own diagonal would give 2121 px, 9% short
    fx = 2000 / math.tan(math.radians(row["hfov"]) / 2)
    assert fx == pytest.approx(20 * 5000 / math.hypot(36, 24), rel=1e-6)
    assert abs(fx / (3.61 / 6.17 * 4000) - 1) < 0.015
    assert 1125 / math.tan(math.radians(row["vfov"]) / 2) == pytest.approx(fx, rel=1e-6)  # square pixels
    assert "FocalLengthIn35mmFilm (4:3 sensor)" in row["camera_source"]


def test_35mm_rule_by_hand():
    d35 = math.hypot(36, 24)
    assert focal_from_35mm(24, 4000, 3000, 4 / 3) == pytest.approx(24 * 5000 / d35)  # full 4:3 frame
    assert focal_from_35mm(24, 3000, 4000, 4 / 3) == pytest.approx(24 * 5000 / d35)  # portrait, same sensor
    assert focal_from_35mm(24, 5472, 3078, 1.5) == pytest.approx(24 * math.hypot(5472, 3648) / d35)  # 16:9 of 3:2
    assert focal_from_35mm(24, 3000, 3000, 4 / 3) == pytest.approx(24 * 5000 / d35)  # square crop: full height


def test_calibrated_focal_length_and_focal_plane_resolution(tmp_path):
    folder = tmp_path / "f"
    folder.mkdir()
    # Mavic 3 Enterprise style: CalibratedFocalLength (pixels) in XMP beats the EXIF values
    write_photo(folder / "M3E.JPG", (5280, 3956), gps=(47.3769, 8.5417, 560.0), model="M3E",
                camera={37386: R(1229, 100), 41989: 24},
                xmp={**GIMBAL, "GpsLatitude": "+47.37690000", "GpsLongtitude": "+8.54170000",
                     "CalibratedFocalLength": "3713.290", "CalibratedOpticalCenterX": "2647.02",
                     "CalibratedOpticalCenterY": "1969.13"})
    # a camera with FocalLength and FocalPlaneXResolution (pixels per cm): fx = 10.6 mm * 2083.3 / 10
    write_photo(folder / "SONY.JPG", (6000, 4000), gps=(47.3770, 8.5418, 560.0), model="ILCE",
                camera={37386: R(106, 10), 41486: R(20833, 10), 41488: 3, 41989: 16}, xmp=GIMBAL)
    assert invoke("poses", "from-images", folder, "--out", tmp_path / "p.csv").exit_code == 0
    got = rows(tmp_path / "p.csv")
    m3e, sony = got["M3E.JPG"], got["SONY.JPG"]
    assert m3e["hfov"] == pytest.approx(2 * math.degrees(math.atan(2640 / 3713.29)))
    assert m3e["camera_source"] == "xmp CalibratedFocalLength" and m3e["position_source"] == "xmp"
    assert sony["hfov"] == pytest.approx(2 * math.degrees(math.atan(3000 / (10.6 * 2083.3 / 10))))
    assert sony["camera_source"].startswith("exif FocalLength and FocalPlaneXResolution")
    assert m3e["alt_reference"] == "take-off point"


def test_refused_photos_are_listed_and_the_rest_written(tmp_path):
    folder = tmp_path / "f"
    (folder / "day2").mkdir(parents=True)
    write_photo(folder / "good.jpg", (400, 300), gps=(10.0, 20.0, 50.0), camera={41989: 24}, xmp=GIMBAL)
    Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(folder / "bare.jpg")  # no metadata at all
    write_photo(folder / "msl.jpg", (400, 300), gps=(10.0, 20.0, 180.0), camera={41989: 24},
                xmp={k: v for k, v in GIMBAL.items() if "Altitude" not in k})  # only EXIF GPSAltitude
    write_photo(folder / "noatt.jpg", (400, 300), gps=(10.0, 20.0, 50.0), camera={41989: 24})  # no XMP attitude
    (folder / "broken.jpg").write_bytes(b"\xff\xd8 not really")
    write_photo(folder / "day2" / "later.jpg", (400, 300), gps=(10.1, 20.1, 50.0), camera={41989: 24}, xmp=GIMBAL)
    out = tmp_path / "poses.csv"
    whole = (folder / "good.jpg").read_bytes()
    (folder / "cut.jpg").write_bytes(whole[: len(whole) // 2])  # a transfer that stopped half-way
    sof = whole.index(b"\xff\xc0")  # baseline frame header: length, precision, height, width
    (folder / "bomb.jpg").write_bytes(whole[: sof + 5] + (20000).to_bytes(2, "big") * 2 + whole[sof + 9 :])
    os.mkfifo(folder / "pipe.jpg")  # would block a reader forever
    r = invoke("poses", "from-images", folder, "--out", out)
    assert r.exit_code == 0, r.output  # the usable photo is written; exit 1 only when none is
    assert list(rows(out)) == ["good.jpg"]
    reasons = {x["image"]: x["reason"] for x in csv.read_csv(tmp_path / "poses.rejects.csv").to_pylist()}
    assert "no GPS position" in reasons["bare.jpg"]
    assert "only EXIF GPSAltitude (180.0 m above sea level); give --ground-elevation" in reasons["msl.jpg"]
    assert "drone-dji:GimbalPitchDegree" in reasons["noatt.jpg"]
    assert "not a readable image" in reasons["broken.jpg"]
    assert "not a readable image" in reasons["cut.jpg"] and "truncated" in reasons["cut.jpg"]
    assert "400000000 pixels) exceeds limit" in reasons["bomb.jpg"] and "is a FIFO" in reasons["pipe.jpg"]
    assert len(reasons) == 7
    # nothing usable at all: exit 1, naming a photo and its reason
    only_bad = tmp_path / "bad"
    only_bad.mkdir()
    (only_bad / "broken.jpg").write_bytes(b"\xff\xd8 not really")
    r = invoke("poses", "from-images", only_bad, "--out", tmp_path / "none.csv")
    assert r.exit_code == 1 and "all 1 photos refused" in r.output and "broken.jpg" in r.output
    assert not (tmp_path / "none.csv").exists()
    # with the ground's height above sea level the EXIF altitude serves; subfolders with --recursive
    r = invoke("poses", "from-images", folder, "--out", out, "--ground-elevation", "30", "--recursive", "--overwrite")
    assert r.exit_code == 0, r.output
    assert len(csv.read_csv(tmp_path / "poses.rejects.csv").to_pylist()) == 6
    got = rows(out)
    assert sorted(got) == ["day2/later.jpg", "good.jpg", "msl.jpg"]
    assert got["msl.jpg"]["alt"] == pytest.approx(150.0) and got["msl.jpg"]["alt_reference"].startswith("sea level")
    assert got["good.jpg"]["alt"] == pytest.approx(120.5 - 30)
    r = invoke("poses", "from-images", folder, "--out", out)
    assert r.exit_code == 1 and "exists; pass --overwrite" in r.output
    r = invoke("poses", "from-images", folder, "--out", out, "--sensor-aspect", "4:x", "--overwrite")
    assert r.exit_code == 2 and "4:x" in r.output


def test_pix4d_camera_attitude_of_other_vendors(tmp_path):
    """senseFly / Parrot / MicaSense write Pix4D's Camera:Yaw/Pitch/Roll (pitch 0 at nadir, 90 forward)."""
    folder = tmp_path / "f"
    folder.mkdir()
    path = write_photo(folder / "IMG_0001.JPG", (4608, 3456), gps=(46.5197, 6.6323, 600.0), model="S.O.D.A.",
                       camera={37386: R(1060, 100), 41989: 29})
    packet = ('<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
              '<rdf:Description rdf:about="" xmlns:Camera="http://pix4d.com/camera/1.0/" '
              'Camera:Yaw="45.50" Camera:Pitch="20.00" Camera:Roll="-1.50"/></rdf:RDF></x:xmpmeta>').encode()
    payload = b"http://ns.adobe.com/xap/1.0/\x00" + packet
    data = path.read_bytes()
    path.write_bytes(data[:2] + b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload + data[2:])
    r = invoke("poses", "from-images", folder, "--out", tmp_path / "p.csv", "--ground-elevation", "400")
    assert r.exit_code == 0, r.output
    row = rows(tmp_path / "p.csv")["IMG_0001.JPG"]
    assert (row["pitch"], row["yaw"], row["roll"]) == (-70.0, 45.5, -1.5)
    assert row["attitude_source"] == "xmp pix4d camera" and row["alt"] == pytest.approx(200.0)


def test_photos_without_attitude_as_nadir_along_the_track_and_linked_into_a_dataset(tmp_path):
    """Stripped photos (GPS, no XMP): --assume-nadir gives pitch -90, roll 0 and the track's azimuth;
    --dataset makes them the dataset's drone images (hard links, never symbolic ones)."""
    folder = tmp_path / "f"
    folder.mkdir()
    # flying due east along a parallel, then north; capture order from DateTimeOriginal, not the names
    fixes = [("c.jpg", 40.0, 15.0000, "2024:05:01 10:00:00"), ("a.jpg", 40.0, 15.0010, "2024:05:01 10:00:05"),
             ("b.jpg", 40.0010, 15.0010, "2024:05:01 10:00:10")]
    for name, lat, lon, when in fixes:
        write_photo(folder / name, (400, 300), gps=(lat, lon, 80.0), camera={41989: 24, 36867: when})
    (folder / "x.jpg").write_bytes(b"\xff\xd8 not really")
    out = tmp_path / "p.csv"
    r = invoke("poses", "from-images", folder, "--out", out, "--ground-elevation", "20", "--assume-nadir",
               "--dataset", tmp_path / "ds")
    assert r.exit_code == 0, r.output
    got = rows(out)
    assert list(got) == ["c.jpg", "a.jpg", "b.jpg"]  # capture order
    assert all((g["pitch"], g["roll"]) == (-90.0, 0.0) for g in got.values())
    assert got["c.jpg"]["yaw"] == pytest.approx(90.0, abs=0.1)  # east, to the next fix
    # a.jpg: from c to b, 85 m east and 111 m north: atan2(85, 111) = 37.5 degrees
    east = 0.0010 * 111_320 * math.cos(math.radians(40.0))
    assert got["a.jpg"]["yaw"] == pytest.approx(math.degrees(math.atan2(east, 0.0010 * 111_035)), abs=0.5)
    assert got["b.jpg"]["yaw"] == pytest.approx(0.0, abs=0.1) or got["b.jpg"]["yaw"] == pytest.approx(360.0, abs=0.1)
    assert got["b.jpg"]["attitude_source"] == "assumed nadir, yaw from the flight track"
    images = tmp_path / "ds" / "drone" / "images"
    for name in got:
        linked = images / name
        assert not linked.is_symlink() and linked.read_bytes() == (folder / name).read_bytes()
        assert linked.stat().st_ino == (folder / name).stat().st_ino  # a hard link on one file system
    assert not (images / "x.jpg").exists()
    # a different file already in the dataset is not replaced without --overwrite
    (images / "a.jpg").unlink()
    (images / "a.jpg").write_bytes(b"other")
    r = invoke("poses", "from-images", folder, "--out", out, "--overwrite", "--dataset", tmp_path / "ds",
               "--ground-elevation", "20", "--assume-nadir")
    assert r.exit_code == 0 and (images / "a.jpg").read_bytes() == (folder / "a.jpg").read_bytes()
    r = invoke("poses", "from-images", folder, "--out", tmp_path / "q.csv", "--dataset", tmp_path / "ds",
               "--ground-elevation", "20")
    assert r.exit_code == 1 and "--assume-nadir" in r.output  # without it, no attitude: refused


def test_with_a_takeoff_point_altitudes_keep_their_datum_for_a_dem(tmp_path):
    """--takeoff: DJI's RelativeAltitude stays above the take-off point (alt_ref takeoff), a GPSAltitude-only photo
    stays above sea level (asl), and the pose loader reads both with the take-off point, as pair --dem does."""
    from gtauav_build.pairing.poses import load_poses

    folder = tmp_path / "f"
    folder.mkdir()
    write_photo(folder / "dji.jpg", (400, 300), gps=(10.0, 20.0, 152.34), camera={41989: 24}, xmp=GIMBAL)
    write_photo(folder / "msl.jpg", (400, 300), gps=(10.001, 20.0, 180.0), camera={41989: 24},
                xmp={k: v for k, v in GIMBAL.items() if "Altitude" not in k})
    out = tmp_path / "poses.csv"
    assert invoke("poses", "from-images", folder, "--out", out, "--takeoff", "9.999,19.998").exit_code == 0
    got = rows(out)
    assert (got["dji.jpg"]["alt"], got["dji.jpg"]["alt_ref"]) == (120.5, "takeoff")
    assert (got["msl.jpg"]["alt"], got["msl.jpg"]["alt_ref"]) == (180.0, "asl")
    assert {(r["takeoff_lat"], r["takeoff_lon"]) for r in got.values()} == {(9.999, 19.998)}
    poses = load_poses(out)
    assert sorted(poses.alt_ref.tolist()) == ["asl", "takeoff"] and set(poses.takeoff) >= {"lat", "lon"}
    both = invoke("poses", "from-images", folder, "--out", out, "--takeoff", "9.999,19.998", "--ground-elevation", 3,
                  "--overwrite")
    assert both.exit_code == 2 and "--ground-elevation" in both.output
