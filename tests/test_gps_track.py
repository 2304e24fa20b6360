"""syndist.recording.read_gps_track and `syndist import --gps`: speed from a GPS track, against closed forms."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from syndist import cli
from syndist.camera_opencv import write_opencv_fisheye
from syndist.recording import RecordingError, haversine_distance, read_gps_track
from syndist.woodscape import woodscape_camera

R = 6_371_008.8  # the sphere's radius (m), as the code is documented to use


def meridian_csv(path, times, north_metres, lat0=48.0, lon=11.5):
    """A track along the meridian ``lon``: the fix at time t is ``north_metres(t)`` north of ``lat0``
    (an arc of a great circle, so its length is R·Δφ exactly)."""
    rows = [f"{t:.6f},{lat0 + math.degrees(north_metres(t) / R):.12f},{lon}" for t in times]
    path.write_text("time_s,latitude,longitude\n" + "\n".join(rows) + "\n", encoding="utf-8")
    return path


def test_haversine_along_a_meridian_and_the_equator():
    # 1° of latitude is R·π/180 on any meridian; 1° of longitude too on the equator, cos φ of it elsewhere
    assert haversine_distance(10.0, 3.0, 11.0, 3.0) == pytest.approx(R * math.pi / 180, rel=1e-12)
    assert haversine_distance(0.0, 3.0, 0.0, 4.0) == pytest.approx(R * math.pi / 180, rel=1e-12)
    # a quarter of a great circle: pole to equator
    assert haversine_distance(90.0, 0.0, 0.0, 77.0) == pytest.approx(R * math.pi / 2, rel=1e-12)


def test_constant_speed_along_a_meridian(tmp_path):
    v = 12.5  # m/s = 45 km/h
    log = read_gps_track(meridian_csv(tmp_path / "gps.csv", np.arange(0, 3.01, 0.2), lambda t: v * t))
    frames = np.arange(0, 3.0, 1 / 30)
    np.testing.assert_allclose(log.at(frames, tmp_path), np.full(frames.shape, v * 3.6), rtol=1e-6, atol=0)


def test_constant_acceleration_gives_a_linear_speed(tmp_path):
    """s(t) = v0·t + a·t²/2: an interval's mean speed is the speed at its middle, v0 + a·t_mid, so the log,
    interpolated linearly between middles, gives v0 + a·t inside [first middle, last middle]."""
    v0, a = 5.0, 1.5
    log = read_gps_track(meridian_csv(tmp_path / "gps.csv", np.arange(0, 4.01, 0.5),
                                      lambda t: v0 * t + a * t * t / 2))
    frames = np.arange(0.25, 3.75, 1 / 30)
    np.testing.assert_allclose(log.at(frames, tmp_path), (v0 + a * frames) * 3.6, rtol=1e-6, atol=0)


def test_gpx_track(tmp_path):
    v = 10.0
    points = "".join(f'<trkpt lat="{48 + math.degrees(v * t / R):.12f}" lon="11.5"><time>2024-05-01T12:00:'
                     f'{t:06.3f}Z</time></trkpt>' for t in np.arange(0, 2.01, 0.5))
    path = tmp_path / "drive.gpx"
    path.write_text('<?xml version="1.0"?><gpx version="1.1" xmlns="http://www.topografix.com/GPX/1/1">'
                    f"<trk><trkseg>{points}</trkseg></trk></gpx>", encoding="utf-8")
    log = read_gps_track(path)
    np.testing.assert_allclose(log.at(np.array([0.0, 0.7, 2.0]), path), [36.0] * 3, rtol=1e-6, atol=0)


@pytest.mark.parametrize("rows, message", [
    ("time_s,lat,lon\n0,48,11\n", ":1: expected a header with time_s, latitude and longitude, got time_s,lat,lon"),
    ("time_s,latitude,longitude\n0,48,11\n0.2,48.0001,x\n",
     ":3: expected numbers in time_s, latitude and longitude, got '0.2', '48.0001', 'x'"),
    ("time_s,latitude,longitude\n0,48,11\n0.2,48.0001,11\n0.1,48.0002,11\n",
     ":4: time 0.1 is not after the previous fix's 0.2 (timestamps must increase)"),
    ("time_s,latitude,longitude\n0,48,11\n0.2,48.0001,11\n0.2,48.0002,11\n",
     ":4: time 0.2 is not after the previous fix's 0.2 (timestamps must increase)"),
    ("time_s,latitude,longitude\n0,48,11\n0.2,48.0001,11\n3.0,48.0002,11\n",
     ":4: a gap of 2.800 s since the previous fix (at most 2.0 s)"),
    ("time_s,latitude,longitude\n0,48,11\n0.2,91,11\n",
     ":3: expected a finite time, latitude in [−90, 90] and longitude in [−180, 180] degrees, got 0.2, 91.0, 11.0"),
    ("time_s,latitude,longitude\n0,48,11\n", ": expected at least two GPS fixes, got 1"),
])
def test_bad_gps_files_name_file_and_line(tmp_path, rows, message):
    path = tmp_path / "gps.csv"
    path.write_text(rows, encoding="utf-8")
    with pytest.raises(RecordingError) as error:
        read_gps_track(path)
    assert str(error.value) == f"{path}{message}"


def test_import_with_gps_writes_the_speed(tmp_path, capsys):
    """`syndist import --frames DIR --gps track.csv`: each vehicle file holds the track's speed."""
    camera = woodscape_camera("FV", 64, 48)
    K, D, _ = camera.to_opencv_fisheye()
    write_opencv_fisheye(tmp_path / "calibration.yaml", K, D, 64, 48)
    frames = tmp_path / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):
        cv2.imwrite(str(frames / f"{i:03d}.png"), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    v = 8.0  # m/s
    gps = meridian_csv(tmp_path / "gps.csv", np.arange(0, 0.41, 0.1), lambda t: v * t)
    out = tmp_path / "out"
    assert cli.main(["import", "--frames", str(frames), "--fps", "10", "--calibration",
                     str(tmp_path / "calibration.yaml"), "--gps", str(gps), "--out", str(out)]) == 0
    assert "3 samples" in capsys.readouterr().out
    for stem in ("00000_FV", "00002_FV"):
        vehicle = json.loads((out / "vehicle_data" / "rgb_images" / f"{stem}.json").read_text())
        assert float(vehicle["ego_speed"]) == pytest.approx(v * 3.6, rel=1e-5)
    assert json.loads((out / "import.json").read_text())["metric_scale"] is True
    # --speed and --gps together: refused by the parser
    with pytest.raises(SystemExit):
        cli.main(["import", "--frames", str(frames), "--calibration", str(tmp_path / "calibration.yaml"),
                  "--gps", str(gps), "--speed", str(gps), "--out", str(out)])
