"""Drone video in (#36): DJI .SRT telemetry in the formats the drones write, frames with the pose their
time's telemetry gives, on a flight rendered with its truth."""

from __future__ import annotations

import math
import re
import time

import numpy as np
import pyarrow as pa
import pytest
from pyarrow import csv

from gtauav_build.errors import InputError
from gtauav_build.interop.srt import parse_srt, read_srt

from .conftest import invoke

# As the drones write them (public samples and descriptions: DJI_SRT_Parser's air2s.srt and sample2.SRT,
# forum posts of Mavic 3 and Phantom 4 files); values chosen here.
MAVIC3 = (
    "1\r\n00:00:00,000 --> 00:00:00,033\r\n<font size=\"28\">FrameCnt: 1, DiffTime: 33ms\r\n2023-05-10 14:23:45.123\r\n"
    "[iso: 100] [shutter: 1/1000.0] [fnum: 1.7] [ev: 0] [color_md: default] [focal_len: 24.00] [latitude: 46.518234] "
    "[longitude: 6.632145] [rel_alt: 85.300 abs_alt: 512.421] [ct: 5500] </font>\r\n\r\n"
    "2\r\n00:00:00,033 --> 00:00:00,066\r\n<font size=\"28\">FrameCnt: 2, DiffTime: 33ms\r\n2023-05-10 14:23:45.156\r\n"
    "[iso: 100] [shutter: 1/1000.0] [fnum: 1.7] [ev: 0] [color_md: default] [focal_len: 24.00] [latitude: 46.518236] "
    "[longtitude: 6.632149] [rel_alt: 85.400 abs_alt: 512.521] [ct: 5500] </font>\r\n\r\n"
    "3\r\n00:00:00,066 --> 00:00:00,100\r\n<font size=\"28\">FrameCnt: 3, DiffTime: 34ms\r\n2023-05-10 14:23:45.190\r\n"
    "[iso: 100] [shutter: 1/1000.0] [fnum: 1.7] [ev: 0] [color_md: default] [focal_len: 24.00] [latitude: 46.5182"
)  # the third subtitle cut short, as a file copied off a drone whose battery died
AIR2S = (
    "1\n00:00:00,000 --> 00:00:00,033\n<font size=\"36\">SrtCnt : 1, DiffTime : 33ms\n2022-08-07 13:40:40,774,808\n"
    "[iso : 100] [shutter : 1/80.0] [fnum : 280] [ev : 0] [ct : 5744] [color_md : default] [focal_len : 240] "
    "[latitude: 41.424724] [longitude: 2.234156] [altitude: 117.000000] </font>\n\n"
)
PHANTOM4 = (
    "1\n00:00:00,000 --> 00:00:01,000\n2019-06-01 10:00:00\nF/2.8, SS 320, ISO 100, EV 0, DZOOM 1.000, GPS (-122.3912, "
    "37.7717, 19), D 24.12m, H 85.80m, H.S 2.10m/s, V.S 0.00m/s, F.PRY (-3.5°, 1.2°, 45.3°), G.PRY (-90.0°, 0.0°, "
    "-179.6°)\n\n"
)
MAVICPRO = (
    "1\n00:00:01,000 --> 00:00:02,000\nHOME(131.1660,-25.2088) 2017.07.29 15:18:50\nGPS(131.1660,-25.2088,14) "
    "BAROMETER:4.6\nISO:100 Shutter:60 EV: Fnum:2.2 \n\n"
    "2\n00:00:02,000 --> 00:00:03,000\nHOME(131.1660,-25.2088) 2017.07.29 15:18:51\nGPS(131.1661,-25.2088,15) Hb:5.1\n"
    "ISO:100 Shutter:60 EV: Fnum:2.2 \n\n"
)


def test_each_dji_format_is_read_as_the_drone_meant_it():
    tel = parse_srt("\ufeff" + MAVIC3, "m3.SRT")  # a byte-order mark and Windows line ends
    assert [r["index"] for r in tel.rows] == [1, 2] and tel.refused[0][0] == 3 and "cut short" in tel.refused[0][1]
    a, b = tel.rows
    assert (a["lat"], a["lon"], a["rel_alt"], a["abs_alt"], a["focal_len"]) == (46.518234, 6.632145, 85.3, 512.421, 24.0)
    assert b["lon"] == 6.632149 and b["time_s"] == 0.033 and a["datetime"] == "2023-05-10T14:23:45.123"
    (r,) = parse_srt(AIR2S, "air2s.srt").rows  # "altitude", spaces before the colons, focal_len in tenths
    assert (r["lat"], r["lon"], r["altitude"], r["focal_len"]) == (41.424724, 2.234156, 117.0, 24.0)
    assert "rel_alt" not in r and r["datetime"] == "2022-08-07T13:40:40.774"
    (r,) = parse_srt(PHANTOM4, "p4.srt").rows  # GPS (lon, lat, satellites); H above home; G.PRY the gimbal's
    assert (r["lat"], r["lon"], r["satellites"], r["rel_alt"]) == (37.7717, -122.3912, 19.0, 85.8)
    assert (r["gimbal_pitch"], r["gimbal_roll"], r["gimbal_yaw"], r["drone_yaw"]) == (-90.0, 0.0, -179.6, 45.3)
    assert r["format"] == "comma"
    rows = parse_srt(MAVICPRO, "mp.srt").rows  # HOME / GPS (lon, lat), BAROMETER or Hb
    assert [(r["lat"], r["lon"], r["rel_alt"], r["format"]) for r in rows] == [
        (-25.2088, 131.166, 4.6, "mavic-pro"), (-25.2088, 131.1661, 5.1, "mavic-pro")]
    assert rows[0]["time_s"] == 1.0 and rows[1]["datetime"] == "2017-07-29T15:18:51.000"


def test_order_time_and_mixed_files_are_decided_as_documented():
    # latitude first, told by a second value past 90: every record of the file is read that way
    swapped = MAVICPRO.replace("HOME(131.1660,-25.2088)", "HOME(-25.2088,131.1660)").replace(
        "GPS(131.1660,-25.2088,14)", "GPS(-25.2088,131.1660,14)").replace("GPS(131.1661,-25.2088,15)",
                                                                         "GPS(-25.2088,131.1661,15)")
    assert [(r["lat"], r["lon"]) for r in parse_srt(swapped, "s.srt").rows] == [(-25.2088, 131.166), (-25.2088, 131.1661)]
    # no time codes: the date-time counts from the first record
    bare = "\n\n".join(b.split("\n", 2)[2] for b in MAVICPRO.strip().split("\n\n"))
    assert [r["time_s"] for r in parse_srt(bare, "b.srt").rows] == [0.0, 1.0]
    # two families in one file (no blank line between them), and a record that jumps 9000 km
    mixed = MAVIC3.split("3\r\n00:00:00,066")[0] + PHANTOM4.replace("00:00:00,000 --> 00:00:01,000",
                                                                    "00:00:05,000 --> 00:00:06,000").replace("1\n", "3\n", 1)
    tel = parse_srt(mixed, "mixed.srt")
    assert [r["format"] for r in tel.rows] == ["bracketed", "bracketed", "comma"]
    assert "position jumps" in tel.rows[2]["note"] and len(tel.usable().rows) == 2
    back = MAVIC3.replace("00:00:00,033 --> 00:00:00,066", "00:00:00,000 --> 00:00:00,033")
    assert "time goes back" in parse_srt(back, "back.srt").rows[1]["note"]


def _bracketed(i: int, values: str) -> str:
    return (f"{i}\n00:00:{i:02d},000 --> 00:00:{i:02d},033\n2023-05-10 14:23:{i:02d}.000\n"
            f"[focal_len: 24.00] [latitude: 46.51823{i}] [longitude: 6.632145] [rel_alt: 85.300 abs_alt: 512.421] {values}\n\n")


def test_a_value_is_read_whole_or_its_record_refused():
    """#54 items 7, 11 and 12: never a number cut at a comma or an exponent, never an impossible camera."""
    text = (_bracketed(1, "") + _bracketed(2, "").replace("46.518232", "46,518232")
            + _bracketed(3, "").replace("46.518233", "4.6518233e1")
            + _bracketed(4, "[gb_yaw: 10.0 gb_pitch: -270.0 gb_roll: 0.0]")
            + _bracketed(5, "").replace("focal_len: 24.00", "focal_len: 0.00")
            + _bracketed(6, "").replace("focal_len: 24.00", "focal_len: -24.00")
            + _bracketed(7, "[gb_yaw: 10.0 gb_pitch: -90.0 gb_roll: 0.0]"))
    tel = parse_srt(text, "values.srt")
    assert [r["index"] for r in tel.rows] == [1, 3, 7]
    assert tel.rows[1]["lat"] == pytest.approx(46.518233)  # the exponent read, not cut to 4.65
    assert tel.rows[2]["gimbal_pitch"] == -90.0
    why = dict(tel.refused)
    assert "a decimal comma" in why[2] and "46.518232" in why[2]
    assert "gimbal pitch -270" in why[4]
    assert "focal_len 0 mm is no lens" in why[5] and "focal_len -24 mm is no lens" in why[6]


def test_a_long_run_of_letters_is_read_in_linear_time():
    """#54 item 13: 1 MB of letters inside brackets (and of '<') took about 1.5 h with a regex that tried each
    letter as a key's start; now a fraction of a second."""
    junk = "[" + "a" * 1_000_000 + "] " + "<" * 200_000
    t0 = time.perf_counter()
    tel = parse_srt(_bracketed(1, junk), "junk.srt")
    assert time.perf_counter() - t0 < 20  # quadratic: hours
    assert [r["index"] for r in tel.rows] == [1]


def test_outputs_never_replace_inputs_devices_or_files_of_the_user(tmp_path):
    """#54 items 1, 2, 3 and 5, each refused in one line with nothing lost (every one was replaced or deleted)."""
    import os
    import stat

    from gtauav_build.tables.atomic import remove_stale_temporaries, temporary_path

    srt = tmp_path / "DJI_0001.SRT"
    srt.write_text(MAVIC3)
    before = srt.read_bytes()
    r = invoke("poses", "from-srt", srt, "--out", srt, "--overwrite")  # --out the input itself
    assert r.exit_code == 1 and "is an input of this command" in r.output and srt.read_bytes() == before
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    r = invoke("poses", "from-srt", srt, "--out", fifo, "--overwrite")  # a FIFO (or /dev/null) stays what it is
    assert r.exit_code == 1 and "not a regular file" in r.output and stat.S_ISFIFO(os.stat(fifo).st_mode)
    stale = tmp_path / "t.rejects.csv"  # the user's file under the name the rejects would take
    stale.write_text("mine\n")
    r = invoke("poses", "from-srt", srt, "--out", tmp_path / "t.csv")
    assert r.exit_code == 1 and "t.rejects.csv exists" in r.output and stale.read_text() == "mine\n"
    assert not (tmp_path / "t.csv").exists()
    named = tmp_path / "in.rejects.csv"  # an input named like the rejects of --out in.csv
    named.write_bytes(before)
    r = invoke("poses", "from-srt", named, "--out", tmp_path / "in.csv", "--overwrite")
    assert r.exit_code == 1 and "is an input" in r.output and named.read_bytes() == before
    mosaic = tmp_path / "world.mp4"  # synth flight --out its own --mosaic wrote a 2 KB video over the GeoTIFF
    mosaic.write_bytes(b"II*\x00" + bytes(64))
    r = invoke("synth", "flight", "--mosaic", mosaic, "--out", mosaic, "--overwrite")
    assert r.exit_code == 1 and "is an input" in r.output and mosaic.stat().st_size == 68
    thesis, ours = tmp_path / "thesis.part-2.txt", temporary_path(tmp_path / "x.csv")
    thesis.write_text("chapter 2\n")
    ours.write_text("half-written\n")
    assert remove_stale_temporaries(tmp_path) == 1 and thesis.exists() and not ours.exists()


def test_a_flight_that_cannot_be_a_video_is_refused_before_anything_is_written(tmp_path):
    """#54 items 16 and 17: these exited 0 with a 0-frame video, or said "no mp4v encoder"."""
    from gtauav_build.synth.world_files import write_world

    world = write_world(tmp_path / "w.tif", size=256, gsd=1.0, seed=1)[0]
    for args, says in ((["--seconds", "0.001"], "makes 0 frame(s)"), (["--size", "1x1"], "--size 1x1"),
                       (["--size", "100000x100000"], "--size 100000x100000")):
        r = invoke("synth", "flight", "--mosaic", world, "--out", tmp_path / "f.mp4", *args)
        assert r.exit_code == 2 and says in r.output, (args, r.output)
    r = invoke("synth", "flight", "--mosaic", world, "--out", tmp_path / "f.avi")
    assert r.exit_code == 2 and "ending in .mp4" in r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.tif"]


def test_a_track_overwritten_keeps_nothing_of_the_last_one_but_the_users_files(tmp_path):
    """#54 item 18: a rerun that placed nothing kept the old track.gpx / .geojson and every old keyframe."""
    from gtauav_build.locate.track import clear_previous

    (tmp_path / "keyframes").mkdir()
    stale = [tmp_path / "track.gpx", tmp_path / "track.geojson", tmp_path / "keyframes" / "000010.jpg",
             tmp_path / "keyframes" / "1234567.jpg"]
    mine = [tmp_path / "keyframes" / "notes.txt", tmp_path / "keyframes" / "best-000010.jpg", tmp_path / "flight.mp4"]
    for p in stale + mine:
        p.write_text("x")
    clear_previous(tmp_path)
    assert not any(p.exists() for p in stale) and all(p.exists() for p in mine)


def test_from_srt_writes_every_record_and_refuses_files_without_one(tmp_path):
    (tmp_path / "m3.SRT").write_bytes(b"\xef\xbb\xbf" + MAVIC3.encode())
    r = invoke("-q", "poses", "from-srt", tmp_path / "m3.SRT", "--out", tmp_path / "t.csv")
    assert r.exit_code == 0, r.output
    t = csv.read_csv(tmp_path / "t.csv").to_pydict()
    assert t["index"] == [1, 2] and t["lat"] == [46.518234, 46.518236] and t["format"] == ["bracketed"] * 2
    rej = csv.read_csv(tmp_path / "t.rejects.csv").to_pydict()
    assert rej["index"] == [3] and "cut short" in rej["reason"][0]
    (tmp_path / "empty.SRT").write_text("1\n00:00:00,000 --> 00:00:01,000\nno telemetry here\n")
    r = invoke("poses", "from-srt", tmp_path / "empty.SRT", "--out", tmp_path / "e.csv")
    assert r.exit_code == 1 and "no usable telemetry record" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "e.csv").exists()
    with pytest.raises(InputError, match="binary data"):
        (tmp_path / "bin.SRT").write_bytes(b"\x00\x01\x02" * 100)
        read_srt(tmp_path / "bin.SRT")


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    from gtauav_build.synth.world_files import write_world

    tmp = tmp_path_factory.mktemp("flight")
    world = write_world(tmp / "world.tif", size=1024, gsd=0.5, seed=5)[0]  # the second world, seen from above
    r = invoke("-q", "synth", "flight", "--mosaic", world, "--out", tmp / "fl.mp4", "--seconds", "6", "--fps", "10",
               "--size", "320x180", "--alt", "60", "--tilt", "25")
    assert r.exit_code == 0, r.output
    return {"tmp": tmp, "world": world, "video": tmp / "fl.mp4", "srt": tmp / "fl.SRT", "truth": tmp / "fl.truth.csv"}


def test_frames_get_the_pose_of_their_time(flight):
    """#36 target: each frame's pose is the truth at its time (0.1 m, 0.1 degrees), the SRT beside the video
    found by itself; the file pairs as it is."""
    out = flight["tmp"] / "frames.csv"
    r = invoke("-q", "poses", "from-video", flight["video"], "--out", out, "--every", "0.3")
    assert r.exit_code == 0, r.output
    rows = csv.read_csv(out).to_pylist()
    truth = {t["frame"]: t for t in csv.read_csv(flight["truth"]).to_pylist()}
    assert [r["frame"] for r in rows] == [3 * k for k in range(20)]
    from gtauav_build.geo.crs import lonlat_to_dataset
    from gtauav_build.tiles.source import open_mosaic

    with open_mosaic(flight["world"]) as m:
        x, y = lonlat_to_dataset(np.array([r["lon"] for r in rows]), np.array([r["lat"] for r in rows]), m.crs_wkt, "t")
    for i, r in enumerate(rows):
        t = truth[r["frame"]]
        assert math.hypot(x[i] - t["x"], y[i] - t["y"]) < 0.1 and abs(r["alt"] - t["alt"]) < 0.01
        for k in ("roll", "pitch", "yaw", "hfov"):
            assert abs((r[k] - t[k] + 180) % 360 - 180) < 0.1, (k, r[k], t[k])
        assert r["hfov_source"].startswith("srt focal_len") and (flight["tmp"] / "fl_frames" / r["image"]).is_file()
    first = (flight["tmp"] / "fl_frames" / rows[0]["image"]).stat().st_mtime_ns
    again = invoke("-q", "poses", "from-video", flight["video"], "--out", flight["tmp"] / "other.csv", "--every", "1")
    assert again.exit_code == 1 and "already holds frames" in again.output  # #54 item 4: not overwritten unasked
    assert (flight["tmp"] / "fl_frames" / rows[0]["image"]).stat().st_mtime_ns == first
    assert not (flight["tmp"] / "other.csv").exists()
    ds = flight["tmp"] / "ds"
    assert invoke("-q", "tile", flight["world"], ds, "--zooms", "1-2").exit_code == 0
    r = invoke("-q", "poses", "from-video", flight["video"], "--out", flight["tmp"] / "f2.csv", "--frames", "5",
               "--dataset", ds, "--hfov", "70", "--images", flight["tmp"] / "f2_frames")
    assert r.exit_code == 0, r.output
    assert len(list((ds / "drone" / "images").iterdir())) == 5
    r = invoke("-q", "pair", ds, "--poses", flight["tmp"] / "f2.csv")
    assert r.exit_code == 0, r.output


def test_videos_and_telemetry_that_cannot_serve(flight, tmp_path, monkeypatch):
    """#36 bad input: a video OpenCV cannot open, an SRT that ends before the video, times that go back and a GPS
    glitch, a frame rate of zero: one line each, nothing half-written."""
    (tmp_path / "not.mp4").write_text("this is no video\n")
    (tmp_path / "not.SRT").write_text(MAVIC3)
    r = invoke("poses", "from-video", tmp_path / "not.mp4", "--out", tmp_path / "p.csv")
    assert r.exit_code == 1 and "OpenCV cannot open it as a video" in r.output and not (tmp_path / "p.csv").exists()
    blocks = flight["srt"].read_bytes().decode().split("\r\n\r\n")
    half = tmp_path / "half.SRT"  # the first 3 s of 6
    half.write_bytes(("\r\n\r\n".join(blocks[:30]) + "\r\n\r\n").encode())
    r = invoke("-q", "poses", "from-video", flight["video"], "--srt", half, "--out", tmp_path / "h.csv", "--every", "1",
               "--images", tmp_path / "hf")
    assert r.exit_code == 0, r.output
    assert [r["frame"] for r in csv.read_csv(tmp_path / "h.csv").to_pylist()] == [0, 10, 20]
    rej = csv.read_csv(tmp_path / "h.rejects.csv").to_pydict()
    assert rej["frame"] == [30, 40, 50] and "outside the telemetry (0.00-2.90 s)" in rej["reason"][0]

    def slowed(block, k):  # its time code k times later: a telemetry of 2.5x the video's length
        line = block.split("\r\n")[1]
        a, b = (sum(float(v) * m for v, m in zip(t.replace(",", ".").split(":"), (3600, 60, 1))) for t in line.split(" --> "))
        code = lambda t: f"00:{int(t // 60):02d}:{t % 60:06.3f}".replace(".", ",")  # noqa: E731
        return block.replace(line, f"{code(a * k)} --> {code(b * k)}")

    long = tmp_path / "long.SRT"  # #54 item 9: the header's rate is not the video's (OpenCV reads 0 fps as 25)
    long.write_bytes("\r\n\r\n".join(slowed(b, 2.5) for b in blocks if b.strip()).encode())
    r = invoke("-q", "poses", "from-video", flight["video"], "--srt", long, "--out", tmp_path / "l.csv",
               "--images", tmp_path / "lf")
    assert r.exit_code == 1 and "the header's frame rate is not the video's" in r.output
    assert not (tmp_path / "l.csv").exists() and not (tmp_path / "lf").exists()
    def shifted(block, dlat):
        m = re.search(r"\[latitude: ([-\d.]+)\]", block)
        return block.replace(m.group(0), f"[latitude: {float(m.group(1)) + dlat:.6f}]")

    bad = list(blocks)
    bad[10] = shifted(bad[10], 0.02)  # subtitle 11 jumps 2.2 km in 0.1 s
    bad[15] = bad[15].replace(bad[15].split("\r\n")[1], "00:00:00,200 --> 00:00:00,300")  # 16 goes back in time
    (tmp_path / "bad.SRT").write_bytes("\r\n\r\n".join(bad).encode())
    r = invoke("-q", "poses", "from-video", flight["video"], "--srt", tmp_path / "bad.SRT", "--out", tmp_path / "b.csv",
               "--every", "0.5", "--images", tmp_path / "bf")
    assert r.exit_code == 0, r.output
    got = {r["frame"]: r for r in csv.read_csv(tmp_path / "b.csv").to_pylist()}
    truth = {t["frame"]: t for t in csv.read_csv(flight["truth"]).to_pylist()}
    assert len(got) == 12 and abs(got[10]["lat"] - truth[10]["lat"]) < 2e-6  # left out, its neighbours interpolated
    assert abs(got[15]["lat"] - truth[15]["lat"]) < 2e-6
    import cv2

    real_get = cv2.VideoCapture.get
    monkeypatch.setattr(cv2.VideoCapture, "get", lambda self, prop: 0.0 if prop == cv2.CAP_PROP_FPS else
                        real_get(self, prop))
    r = invoke("poses", "from-video", flight["video"], "--out", tmp_path / "z.csv")
    assert r.exit_code == 1 and "its frame rate is 0" in r.output and not (tmp_path / "z.csv").exists()


def test_track_places_every_frame_of_the_flight_on_the_map(flight):
    """#36 item 3 end to end: keyframes on the map, flow between them, the filter; every frame placed near its
    truth; the files QGIS and map tools open; the picture."""
    import json

    ds, index = flight["tmp"] / "tds", flight["tmp"] / "tindex"
    assert invoke("-q", "tile", flight["world"], ds, "--zooms", "1-3").exit_code == 0
    r = invoke("-q", "index", ds, "--backbone", "tf_efficientnet_lite0", "--pretrained", "--img-size", "64",
               "--out", index)
    assert r.exit_code == 0, r.output
    out = flight["tmp"] / "track"
    r = invoke("-q", "track", index, flight["video"], "--out", out, "--fps", "10")
    assert r.exit_code == 0, r.output
    rows = csv.read_csv(out / "track.csv").to_pylist()
    truth = {t["frame"]: t for t in csv.read_csv(flight["truth"]).to_pylist()}
    assert len(rows) == 60 and all(r["x"] is not None for r in rows)
    err = np.array([math.hypot(r["x"] - truth[r["frame"]]["x"], r["y"] - truth[r["frame"]]["y"]) for r in rows])
    assert (err < 5).mean() >= 0.95 and err.max() < 20, np.round(err, 1)
    assert {r["source"] for r in rows} >= {"map", "flow"} and not any(r["jump"] for r in rows)
    heading = np.array([abs((r["heading_deg"] - truth[r["frame"]]["yaw"] + 180) % 360 - 180) for r in rows])
    assert np.median(heading) < 3
    s = json.loads((out / "summary.json").read_text())
    assert s["placed"] == 60 and s["map_fixes"] >= 3
    gpx = (out / "track.gpx").read_text()
    assert gpx.count("<trkpt ") == 60 and 'xmlns="http://www.topografix.com/GPX/1/1"' in gpx
    geo = json.loads((out / "track.geojson").read_text())
    assert geo["features"][0]["geometry"]["type"] == "LineString"
    r = invoke("-q", "show", "track", out, "--out", flight["tmp"] / "track.png")
    assert r.exit_code == 0 and (flight["tmp"] / "track.png").read_bytes()[:4] == b"\x89PNG"
    r = invoke("-q", "locate", index, out / "keyframes", "--out", out)  # a track folder holds no fixes
    assert r.exit_code == 2 and "holds a track" in r.output
    # a folder of frames with their pose file (positions never read: they are blanked here)
    frames, poses = flight["tmp"] / "fv", flight["tmp"] / "fv.csv"
    assert invoke("-q", "poses", "from-video", flight["video"], "--out", poses, "--every", "0.2", "--images",
                  frames).exit_code == 0
    text = csv.read_csv(poses)
    csv.write_csv(text.drop(["lat", "lon"]), poses)
    r = invoke("-q", "track", index, frames, "--poses", poses, "--fps", "5", "--out", flight["tmp"] / "ftrack")
    assert r.exit_code == 0, r.output
    rows = csv.read_csv(flight["tmp"] / "ftrack" / "track.csv").to_pylist()
    err = [math.hypot(r["x"] - truth[2 * r["frame"]]["x"], r["y"] - truth[2 * r["frame"]]["y"]) for r in rows]
    assert len(rows) == 30 and max(err) < 5, np.round(err, 1)
    # #54 items 8 and 16: refused in one line, where they were taken and then ignored (or ran backwards)
    for args, says in ((["--start", "nan,nan"], "latitude within"), (["--start", "91,0"], "latitude within"),
                       (["--srt", flight["video"].with_suffix(".SRT")], "is a folder of frames")):
        r = invoke("-q", "track", index, frames, "--poses", poses, "--out", flight["tmp"] / "bad", *args)
        assert r.exit_code == 2 and says in r.output, (args, r.output)
    r = invoke("-q", "track", index, flight["video"], "--poses", poses, "--out", flight["tmp"] / "bad")
    assert r.exit_code == 2 and "is a video" in r.output
    back = text.drop(["lat", "lon"]).to_pydict()
    back["time_s"] = back["time_s"][::-1]  # the times reversed against the frames' names
    csv.write_csv(pa.table(back), flight["tmp"] / "back.csv")
    r = invoke("-q", "track", index, frames, "--poses", flight["tmp"] / "back.csv", "--out", flight["tmp"] / "bad")
    assert r.exit_code == 1 and "time_s goes from" in r.output and not (flight["tmp"] / "bad" / "track.csv").exists()


def _straight_chain(n, step, bias):
    """A drone flying east at ``step`` metres a frame; its chain, anchored on a fix at frame 0, overestimates the
    distance flown by ``bias`` (corners above the ground move faster than the ground): raw = truth * (1 + bias)."""
    from gtauav_build.locate.trajectory import Chain

    truth = np.stack([np.arange(n) * step, np.zeros(n)], -1)
    return truth, Chain(truth * (1 + bias), np.zeros(n, bool), first=0)


def test_a_stretch_is_moved_in_proportion_to_the_distance_flown():
    """A chain that drifts by a bias (relief): the fix at its end re-solves it exactly, a hand-worked case; a fix
    confirmed inside the stretch is a knot of its own; frames before the first fix and after the last are not moved."""
    from gtauav_build.locate.trajectory import corrections

    truth, chain = _straight_chain(21, 10.0, 0.2)  # 200 m flown, the chain says 240 m at frame 20
    chain.anchors[20] = chain.raw[20].copy()  # the chain's prediction at the fix...
    chain.raw[20] = truth[20]  # ...re-anchored on it
    s = chain.distance()
    assert s[20] == pytest.approx(240.0)  # the chain's own distance: 228 m to frame 19, 12 m on to its prediction
    fixed = chain.raw + corrections(chain, s)
    np.testing.assert_allclose(fixed[:21], truth[:21], atol=1e-9)
    # a knot at frame 10: the correction is 0 at 0, its own at 10, and the fix's at 20, linear in s between
    _, chain = _straight_chain(21, 10.0, 0.0)
    chain.knots[10] = np.array([100.0, 6.0])
    chain.anchors[20] = np.array([200.0, 0.0])
    chain.raw[20] = np.array([200.0, 10.0])
    c = corrections(chain, chain.distance())
    np.testing.assert_allclose(c[5], [0.0, 3.0])
    np.testing.assert_allclose(c[15], [0.0, 8.0])
    np.testing.assert_allclose(c[20], [0.0, 0.0])  # re-anchored: the fix itself
    # the chain lost before a fix (no prediction): the stretch before keeps the last knot's correction
    chain.anchors[20] = np.full(2, np.nan)
    np.testing.assert_allclose(corrections(chain, chain.distance())[15], [0.0, 6.0])
    # frames carried back before the first fix are not moved
    truth, chain = _straight_chain(10, 10.0, 0.0)
    chain.first = 4
    assert not corrections(chain, chain.distance())[:4].any()


def test_the_drift_rate_and_the_90_percent_radius():
    """Observed rates (the disagreement beyond a fix's own radius, per metre flown), their 90% quantile once there
    are enough of them, and each frame's radius from its nearest bounding fix, by hand."""
    from gtauav_build.locate import trajectory as tj

    _, chain = _straight_chain(31, 10.0, 0.0)
    chain.anchors[10] = np.array([100.0, 0.0])  # 100 m flown, off by 13 m: (13 - 3) / 100
    chain.raw[10] = np.array([100.0, 13.0])
    chain.raw[11:] += [0.0, 13.0]  # the chain carries on from the fix
    chain.anchors[30] = chain.raw[30].copy()  # 200 m more, off by 43 m: (43 - 3) / 200
    chain.raw[30] = chain.raw[30] + [0.0, 43.0]
    s = chain.distance()
    obs = tj.drift_observations(chain, s)
    assert obs == pytest.approx([0.1, 0.2])
    assert tj.drift_rate(obs) == pytest.approx(max(0.2, tj.DRIFT_PRIOR))
    assert tj.drift_rate([0.1, 0.2, 0.3, 0.4, 0.5]) == pytest.approx(0.46)  # linear interpolation at 0.9 of 4 gaps
    assert tj.drift_rate([0.0, 0.01]) == tj.DRIFT_PRIOR  # a few calm observations do not undercut the prior
    r = tj.radii(chain, s, 0.2)
    assert r[10] == r[30] == tj.R_FIX
    assert r[3] == pytest.approx(tj.R_FIX + 0.2 * 30)  # 30 m after the fix at 0, 70 m before the one at 10
    assert r[18] == pytest.approx(tj.R_FIX + 0.2 * 80)  # nearer the fix at 10 (80 m) than the one at 30 (120 m)
    chain.raw = np.vstack([chain.raw, chain.raw[30] + [10.0, 0.0]])  # a frame after the last fix
    chain.predicted = np.append(chain.predicted, True)  # held velocity: its distance counts 3 times
    assert tj.radii(chain, chain.distance(), 0.2)[31] == pytest.approx(tj.R_FIX + 0.2 * 10 * tj.PREDICTED_WEIGHT)


def test_a_flight_in_3d_is_rendered_on_the_dsm_at_a_constant_height_over_its_take_off(tmp_path):
    """#53 item 1: `synth flight --dsm --dem --sun` draws each frame as `render --dsm` draws a view (the same ray
    caster and sun), flies at --alt above the take-off ground, writes that height to the SRT and each frame's
    height above the ground to the truth; too low a flight is refused before anything is written."""
    import cv2
    import rasterio

    from gtauav_build.geo.terrain import open_dem
    from gtauav_build.synth.render import Texture, render_view
    from gtauav_build.synth.sunlight import Sun
    from gtauav_build.tiles.source import open_mosaic

    world, dsm, dem = (tmp_path / n for n in ("w.tif", "dsm.tif", "dem.tif"))
    assert invoke("-q", "synth", "map", world, "--size", 400, "--gsd", 0.5, "--world", 2, "--dsm-out", dsm,
                  "--dem-out", dem, "--seed", 5, "--relief", 20).exit_code == 0
    video = tmp_path / "f.mp4"
    r = invoke("-q", "synth", "flight", "--mosaic", world, "--out", video, "--dsm", dsm, "--dem", dem, "--sun",
               "135,40", "--alt", 40, "--size", "192x144", "--fps", 5, "--seconds", 2, "--hfov", 60, "--tilt", 10,
               "--style", "none")
    assert r.exit_code == 0, r.output
    truth = csv.read_csv(tmp_path / "f.truth.csv").to_pylist()
    with rasterio.open(dem) as d:  # the DEM's own cells, sampled here (2 m cells on gentle relief: within 0.5 m)
        ground = np.array([v[0] for v in d.sample([(t["x"], t["y"]) for t in truth])])
    cam_z = np.array([t["cam_z"] for t in truth])
    assert len(truth) == 10 and np.ptp(cam_z) == 0 and abs(cam_z[0] - 40 - ground[0]) < 0.5
    np.testing.assert_allclose([t["agl"] for t in truth], cam_z - ground, atol=0.5)
    tel = read_srt(tmp_path / "f.SRT")
    assert (tel.column("rel_alt") == 40).all() and np.abs(tel.column("abs_alt") - cam_z).max() < 1e-3
    cap = cv2.VideoCapture(str(video))
    frames = [cap.read()[1].astype(int) for _ in truth]
    cap.release()
    w, h, f = 192, 144, 96 / math.tan(math.radians(30))
    with open_mosaic(world) as m:
        tex, bounds, crs = Texture.from_mosaic(m), m.bounds, m.crs_wkt
    surface, lit, flat = open_dem(dsm, crs, bounds), [], []
    for t, z, g in zip(truth, cam_z, ground):
        pose = dict(x=t["x"], y=t["y"], alt=float(z - g), roll=0.0, pitch=t["pitch"], yaw=t["yaw"], fx=f, fy=f,
                    cx=96.0, cy=72.0, cam_z=float(z))
        lit.append(render_view(tex, pose, w, h, surface, Sun(135.0, 40.0))[..., ::-1].astype(int))
        flat.append(render_view(tex, pose, w, h)[..., ::-1].astype(int))
    k = int(np.argmax([np.abs(a - b).mean() for a, b in zip(lit, flat)]))  # where relief and shadows show most
    def smooth(a):  # luma, blurred: MP4 keeps it best (its chroma is subsampled, its blocks are small)
        return cv2.GaussianBlur(cv2.cvtColor(a.astype(np.uint8), cv2.COLOR_BGR2GRAY).astype(np.float32), (0, 0), 2.0)

    near, far = (float(np.abs(smooth(frames[k]) - smooth(v[k])).mean()) for v in (lit, flat))
    assert near < 0.6 * far, (near, far)  # MP4 alone leaves about 2 grey levels
    low = invoke("-q", "synth", "flight", "--mosaic", world, "--out", tmp_path / "low.mp4", "--dsm", dsm, "--alt", 3,
                 "--size", "96x72", "--fps", 5, "--seconds", 2, "--hfov", 60)
    assert low.exit_code == 1 and "fly higher" in low.output and not (tmp_path / "low.mp4").exists()
    sunny = invoke("-q", "synth", "flight", "--mosaic", world, "--out", tmp_path / "s.mp4", "--sun", "135,40")
    assert sunny.exit_code == 2 and "needs --dsm or --dem" in sunny.output
