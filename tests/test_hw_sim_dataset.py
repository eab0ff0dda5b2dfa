"""Dataset source: the ACFR logs through the wire codecs reproduce the logged values exactly."""

from __future__ import annotations

import shutil
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from hw_sim.clock import ClockMode, Pacer
from hw_sim.dataset import load_dataset
from hw_sim.errors import DatasetError
from hw_sim.player import play, truth_message
from hw_sim.transports.can_bus import PythonCanSink
from protocol.can import CanParser
from protocol.lms import decode_telegram, encode_measured_values
from protocol.messages import GroundTruth, decode, encode


def _log(data_dir: Path, run: int) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    ute = np.genfromtxt(data_dir / f"run{run}_ute.csv", delimiter=",", names=True)
    gps = np.genfromtxt(data_dir / f"run{run}_gps.csv", delimiter=",", names=True)
    with np.load(data_dir / f"run{run}_laser.npz") as z:
        laser = {k: z[k] for k in z.files}
    return ute, gps, laser


@pytest.mark.parametrize("run_no", [1, 2])
def test_dataset_reproduces_the_log_bit_for_bit(data_dir: Path, run_no: int) -> None:
    ute, gps, laser = _log(data_dir, run_no)
    run = load_dataset(data_dir, run_no)
    parser = CanParser()
    enc: list[dict[str, int]] = []
    steer: list[dict[str, int]] = []
    for fid, data in zip(run.can_id.tolist(), run.can_data, strict=True):
        f = parser.parse(fid, data.tobytes())
        (enc if f.name == "WheelEncoder" else steer).append(f.values)
    assert parser.stats.errors_by_kind() == dict.fromkeys(parser.stats.errors_by_kind(), 0)
    counts = ute["counts_raw"].astype(np.int64)
    assert [v["encoder_ticks"] for v in enc] == (counts & 0xFFFF).tolist()
    # the 16 bits read back as signed are the logged counts_raw
    ticks = np.array([v["encoder_ticks"] for v in enc], dtype=np.uint16).view(np.int16)
    np.testing.assert_array_equal(ticks, counts)
    assert [v["speed_raw_counts"] for v in enc] == ute["speed_raw"].astype(np.int64).tolist()
    assert [v["steer_raw_counts"] for v in steer] == ute["steer_raw"].astype(np.int64).tolist()
    # the profile's calibration gives ACFR's own physical columns
    np.testing.assert_allclose(run.odom_wheel_speed_mps, ute["speed_mps"], atol=1e-6)
    np.testing.assert_allclose(run.odom_steer_rad, ute["steer_rad"], atol=1e-6)

    words = np.stack([decode_telegram(encode_measured_values(w)).words for w in run.range_words])
    np.testing.assert_array_equal(words, laser["raw"])
    np.testing.assert_array_equal(words & 0x1FFF, laser["range_cm"])

    t0 = min(ute["time_ms"][0], gps["time_ms"][0], laser["t_ms"][0])
    np.testing.assert_array_equal(run.scan_t_ns, ((laser["t_ms"] - t0) * 1e6).astype(np.int64))
    np.testing.assert_array_equal(run.can_t_ns[::2], ((ute["time_ms"] - t0) * 1e6).astype(np.int64))
    msgs: list[GroundTruth] = []
    for k in range(len(run.gps_t_s)):
        fix = decode(encode(truth_message(run, k, k, 0)), GroundTruth)
        assert isinstance(fix, GroundTruth)
        msgs.append(fix)
    np.testing.assert_array_equal([g.x_m for g in msgs], gps["x_east_m"])
    np.testing.assert_array_equal([g.y_m for g in msgs], gps["y_north_m"])


def test_dataset_plays_through_a_bus_in_log_order(data_dir: Path) -> None:
    run = load_dataset(data_dir, 1)
    channel = f"hw_sim_ds_{uuid.uuid4().hex}"
    rx = can.Bus(interface="virtual", channel=channel)
    sink = PythonCanSink("virtual", channel)
    try:
        stats = play(run, Pacer(ClockMode.parse("fast")), can=sink)
        got = []
        while (m := rx.recv(0.5)) is not None:
            got.append((m.arbitration_id, bytes(m.data)))
    finally:
        sink.close()
        rx.shutdown()
    assert stats.can_frames == len(got) == 2 * 8333
    assert got == [(int(i), d.tobytes()) for i, d in zip(run.can_id, run.can_data, strict=True)]
    assert stats.scans == 975 and stats.fixes == 1040


def test_any_folder_in_the_layout_and_clear_errors(data_dir: Path, tmp_path: Path) -> None:
    for name in ("run1_ute.csv", "run1_gps.csv", "run1_laser.npz"):
        shutil.copy(data_dir / name, tmp_path / name.replace("run1", "run7"))
    run = load_dataset(tmp_path, 7)
    assert len(run.scan_t_s) == 975 and len(run.poles_xy) == 0
    with pytest.raises(DatasetError, match="run3_ute.csv"):
        load_dataset(tmp_path, 3)
    (tmp_path / "run8_ute.csv").write_text("time_ms,speed_raw\n1,2\n", encoding="utf-8")
    with pytest.raises(DatasetError, match="counts_raw"):
        load_dataset(tmp_path, 8)


def test_a_run_cut_at_a_time_keeps_every_stream_up_to_it(data_dir: Path) -> None:
    run = load_dataset(data_dir, 1)
    cut = run.until(10.0)
    assert 0 < len(cut.scan_t_s) < len(run.scan_t_s) and cut.scan_t_s.max() <= 10.0
    assert len(cut.odom_t_s) == np.count_nonzero(run.odom_t_s <= 10.0)
    assert len(cut.can_id) == 2 * len(cut.odom_t_s) == len(cut.can_data) == len(cut.can_t_ns)
    assert cut.range_words.shape == (len(cut.scan_t_s), run.range_words.shape[1])
    assert len(cut.gps_xy_m) == len(cut.gps_t_s) == np.count_nonzero(run.gps_t_s <= 10.0)
    sched = cut.schedule()
    assert len(sched) == len(cut.can_id) + len(cut.scan_t_s) + len(cut.gps_t_s)
