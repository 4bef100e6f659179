"""HDF5 session format v1: round trip, validation of malformed files, atomic writes, fuzzing."""

from __future__ import annotations

import dataclasses
import functools
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gnssmocap.errors import InputError
from gnssmocap.io import layout
from gnssmocap.io.atomic import atomic_path
from gnssmocap.io.session import (
    BodyTrajectory,
    Calibration,
    ClockInfo,
    Contacts,
    GnssData,
    ImuStream,
    Reference,
    SensorMount,
    Session,
    Subject,
    Truth,
)
from gnssmocap.io.session_h5 import read_session, validate_session, write_session

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------------------
# sessions built by hand
# ----------------------------------------------------------------------------------------
def _unit_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _traj(rng: np.random.Generator, k: int) -> BodyTrajectory:
    return BodyTrajectory(
        p_L=rng.normal(size=(k, 3)), v_L=rng.normal(size=(k, 3)), q_L=_unit_quats(rng, k), omega=rng.normal(size=(k, 3))
    )


def full_session(seed: int = 1, n: int = 1500) -> Session:
    """A small session with every optional part present (and irregular values everywhere)."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.9, 1.1, size=n) / 240.0)
    imus = {
        "pelvis": ImuStream(
            name="pelvis",
            segment="pelvis",
            t_s=t,
            acc_S=rng.normal(size=(n, 3)),
            gyr_S=rng.normal(size=(n, 3)),
            mag_S=rng.normal(size=(n, 3)) * 50,
            flags=rng.integers(0, 2, size=n).astype(np.uint8),
        ),
        "foot_l": ImuStream(
            name="foot_l", segment="foot_l", t_s=t + 1e-3, acc_S=rng.normal(size=(n, 3)), gyr_S=rng.normal(size=(n, 3))
        ),
    }
    nr = 400
    receiver = ImuStream(
        name="mti",
        segment="receiver",
        t_s=np.arange(nr) / 100.0 - 0.3,
        acc_S=rng.normal(size=(nr, 3)),
        gyr_S=rng.normal(size=(nr, 3)),
        mag_S=rng.normal(size=(nr, 3)),
        clock="receiver",
        flags=np.zeros(nr, np.uint8),
    )
    m = 25
    vel = rng.normal(size=(m, 3))
    vel_valid = np.ones(m, bool)
    vel_valid[[3, 7]] = False
    vel[[3, 7]] = np.nan
    gnss = GnssData(
        t_s=np.arange(m) * 0.25 - 0.3,
        lat_deg=58.4 + rng.normal(size=m) * 1e-5,
        lon_deg=15.57 + rng.normal(size=m) * 1e-5,
        height_m=50 + rng.normal(size=m),
        vel_enu_mps=vel,
        sigma_hor_m=rng.uniform(1, 3, size=m),
        sigma_vert_m=rng.uniform(2, 4, size=m),
        sigma_speed_mps=rng.uniform(0.2, 0.6, size=m),
        fix_quality=rng.choice([1, 2, 4], size=m).astype(np.int8),
        antenna_segment="pelvis",
        lever_arm_B_m=np.array([0.01, -0.02, 0.81]),
        clock="receiver",
        sigma_source="derived",
        vel_valid=vel_valid,
        host_t_s=1.7e9 + np.arange(m) * 0.25 + rng.uniform(0, 0.01, size=m),
    )
    k = 300
    tt = np.arange(k) / 240.0
    truth = Truth(
        t_s=tt,
        segments={"pelvis": _traj(rng, k), "foot_l": _traj(rng, k)},
        sensors={"pelvis": _traj(rng, k), "foot_l": _traj(rng, k)},
        gyro_bias_S={"pelvis": rng.normal(size=(k, 3)) * 1e-3, "foot_l": rng.normal(size=(k, 3)) * 1e-3},
        acc_bias_S={"pelvis": rng.normal(size=3) * 0.05, "foot_l": rng.normal(size=3) * 0.05},
        contacts={"foot_l": rng.integers(0, 2, size=k).astype(bool), "foot_r": np.ones(k, bool)},
        antenna_p_L=rng.normal(size=(k, 3)),
        gnss_t_s=np.arange(m) * 0.25,
        gnss_antenna_p_L=rng.normal(size=(m, 3)),
        gnss_antenna_v_L=rng.normal(size=(m, 3)),
        phases=[(0.0, 0.5, "still"), (0.5, 1.25, "walk")],
        clock_offsets_s={"suit": 0.0, "receiver": 0.3125},
    )
    kc = 120
    contacts = Contacts(
        t_s=np.arange(kc) * 0.1, in_contact={"foot_l": rng.integers(0, 2, size=kc).astype(bool), "foot_r": np.zeros(kc, bool)}
    )
    mounts = {name: SensorMount(r_B_m=rng.normal(size=3) * 0.1, q_BS=_unit_quats(rng, 1)[0]) for name in imus}
    return Session(
        imus=imus,
        subject=Subject(height_m=1.83, segment_lengths_m={"thigh": 0.45, "shank": 0.44}),
        calibration=Calibration(pose="npose", t_start_s=0.25, t_end_s=3.0, mounts=mounts),
        gnss=gnss,
        receiver_imu=receiver,
        contacts=contacts,
        truth=truth,
        reference=Reference(lat_deg=58.4, lon_deg=15.57, height_m=50.0, gravity_mps2=9.8184),
        clocks={"suit": ClockInfo(), "receiver": ClockInfo(offset_s=0.3125, source="estimated", quality=0.97)},
        metadata={"scenario": "walking", "seed": seed, "nested": {"a": [1, 2.5, None], "b": True}},
    )


def minimal_session() -> Session:
    """One stream, nothing optional."""
    t = np.arange(10) / 100.0
    return Session(
        imus={"pelvis": ImuStream("pelvis", "pelvis", t, np.zeros((10, 3)), np.zeros((10, 3)))},
        subject=Subject(1.75),
    )


def gnss_only_session() -> Session:
    m = 5
    return Session(
        imus={},
        subject=Subject(1.70),
        gnss=GnssData(
            t_s=1.7e9 + np.arange(m) * 1.0,
            lat_deg=np.full(m, 58.0),
            lon_deg=np.full(m, 15.0),
            height_m=np.full(m, 40.0),
            vel_enu_mps=np.zeros((m, 3)),
            sigma_hor_m=np.full(m, 2.0),
            sigma_vert_m=np.full(m, 3.0),
            sigma_speed_mps=np.full(m, 0.4),
            fix_quality=np.ones(m, np.int8),
        ),
        clocks={"receiver": ClockInfo(0.0, "unknown")},
    )


def assert_same(a, b, where: str = "session") -> None:
    """Deep equality of dataclasses/dicts/lists/arrays (dtype, shape, values incl. NaN positions)."""
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            if f.name == "source_path":
                continue
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), f"{where}: keys {list(a)} != {list(b)}"
        for key in a:
            assert_same(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), where
        assert a.shape == b.shape, f"{where}: shape {a.shape} != {b.shape}"
        assert a.dtype == b.dtype, f"{where}: dtype {a.dtype} != {b.dtype}"
        np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert a == b and type(a) is type(b), f"{where}: {a!r} != {b!r}"


# ----------------------------------------------------------------------------------------
# round trip
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("make", [full_session, minimal_session, gnss_only_session])
def test_round_trip_is_exact(tmp_path, make):
    s = make()
    path = tmp_path / "s.h5"
    write_session(s, path)
    r = read_session(path)
    assert_same(s, r)
    assert r.source_path == str(path)
    with h5py.File(path, "r") as h5:
        # fixed-length UTF-8 strings (no HDF5 global heap): h5py returns them as bytes
        assert h5.attrs["format"] == b"gnssmocap-session"
        assert h5.attrs["format_version"] == 1
        assert h5.attrs["created_by"].startswith(b"gnssmocap ")


def test_full_round_trip_covers_every_field():
    """The hand-built session really exercises every optional field (so the round trip means something)."""
    s = full_session()
    none_fields = [
        f"{type(obj).__name__}.{f.name}"
        for obj in (s, s.gnss, s.truth, s.receiver_imu, s.imus["pelvis"])
        for f in dataclasses.fields(obj)
        if getattr(obj, f.name) is None and f.name != "source_path"
    ]
    assert none_fields == []


def test_large_arrays_are_compressed_and_checksummed(tmp_path):
    path = tmp_path / "s.h5"
    write_session(full_session(), path)
    with h5py.File(path, "r") as h5:
        acc = h5["/imu/pelvis/acc_S"]
        assert acc.compression == "gzip" and acc.shuffle and acc.fletcher32
        assert acc.attrs["unit"] == b"m/s^2" and acc.dtype == np.float64
        assert h5["/gnss/fix_quality"].dtype == np.int8
        assert h5["/calibration/mounts/pelvis/q_BS"].attrs["unit"] == b"1"


def test_zero_flags_and_float32_input_are_stored_as_declared(tmp_path):
    s = minimal_session()
    s.imus["pelvis"].acc_S = s.imus["pelvis"].acc_S.astype(np.float32)
    s.imus["pelvis"].flags = [0] * 10
    write_session(s, tmp_path / "s.h5")
    r = read_session(tmp_path / "s.h5")
    assert r.imus["pelvis"].acc_S.dtype == np.float64
    assert r.imus["pelvis"].flags.dtype == np.uint8


# ----------------------------------------------------------------------------------------
# malformed files
# ----------------------------------------------------------------------------------------
def _replace(h5: h5py.File, path: str, data, *, unit: str | None = "keep") -> None:
    old_unit = h5[path].attrs.get("unit")
    del h5[path]
    ds = h5.create_dataset(path, data=data)
    if unit == "keep" and old_unit is not None:
        ds.attrs["unit"] = old_unit
    elif unit not in (None, "keep"):
        ds.attrs["unit"] = unit


def _set_row(h5: h5py.File, path: str, row: int, value) -> None:
    data = h5[path][()]
    data[row] = value
    _replace(h5, path, data)


def _drop_all_sources(h5: h5py.File) -> None:
    for key in list(h5["/imu"]):
        del h5["/imu"][key]
    del h5["/gnss"]
    del h5["/calibration/mounts"]


MALFORMED = [
    # (id, mutation on the open file, expected in-file path, expected message part)
    ("wrong_format", lambda h5: h5.attrs.__setitem__("format", "other-format"), "/@format", "expected 'gnssmocap-session'"),
    ("missing_format", lambda h5: h5.attrs.__delitem__("format"), "/@format", "missing attribute"),
    ("future_version", lambda h5: h5.attrs.__setitem__("format_version", 2), "/@format_version", "unsupported format_version 2"),
    ("version_as_text", lambda h5: h5.attrs.__setitem__("format_version", "1"), "/@format_version", "must be a number"),
    ("missing_subject", lambda h5: h5.__delitem__("/subject"), "/subject", "missing group"),
    ("missing_clocks", lambda h5: h5.__delitem__("/clocks"), "/clocks", "missing group"),
    ("missing_calibration", lambda h5: h5.__delitem__("/calibration"), "/calibration", "missing group"),
    ("missing_dataset", lambda h5: h5.__delitem__("/imu/pelvis/acc_S"), "/imu/pelvis/acc_S", "missing dataset"),
    ("missing_gnss_time", lambda h5: h5.__delitem__("/gnss/t_s"), "/gnss/t_s", "missing dataset"),
    ("missing_truth_part", lambda h5: h5.__delitem__("/truth/sensors/foot_l/q_L"), "/truth/sensors/foot_l/q_L", "missing dataset"),
    ("missing_truth_group", lambda h5: h5.__delitem__("/truth/gyro_bias_S"), "/truth/gyro_bias_S", "missing group"),
    ("dataset_for_group", lambda h5: (h5.__delitem__("/imu/foot_l"), h5.create_dataset("/imu/foot_l", data=[1.0])), "/imu/foot_l", "expected a group"),
    ("group_for_dataset", lambda h5: (h5.__delitem__("/gnss/lat_deg"), h5.create_group("/gnss/lat_deg")), "/gnss/lat_deg", "expected a dataset"),
    ("wrong_shape", lambda h5: _replace(h5, "/imu/pelvis/acc_S", np.zeros((1500, 2))), "/imu/pelvis/acc_S", "shape (1500, 2), expected (N, 3)"),
    ("wrong_shape_lever", lambda h5: _replace(h5, "/gnss/lever_arm_B_m", np.zeros(2)), "/gnss/lever_arm_B_m", "expected (3,)"),
    ("scalar_time", lambda h5: _replace(h5, "/contacts/t_s", 1.0), "/contacts/t_s", "shape ()"),
    ("int_time", lambda h5: _replace(h5, "/imu/pelvis/t_s", np.arange(1500)), "/imu/pelvis/t_s", "expected float64"),
    ("float32_time", lambda h5: _replace(h5, "/gnss/t_s", np.arange(25, dtype=np.float32)), "/gnss/t_s", "dtype float32, expected float64"),
    ("string_gyro", lambda h5: _replace(h5, "/imu/foot_l/gyr_S", np.array([["a"] * 3] * 1500, dtype="S1")), "/imu/foot_l/gyr_S", "expected a floating-point type"),
    ("float_fix_quality", lambda h5: _replace(h5, "/gnss/fix_quality", np.ones(25)), "/gnss/fix_quality", "expected an integer type"),
    ("bool_as_int_2", lambda h5: _replace(h5, "/truth/contacts/foot_r", np.full(300, 2, np.int8)), "/truth/contacts/foot_r", "other than 0 and 1"),
    ("wrong_unit", lambda h5: h5["/imu/pelvis/acc_S"].attrs.__setitem__("unit", "g"), "/imu/pelvis/acc_S", "unit is 'g', expected 'm/s^2'"),
    ("wrong_unit_gyro", lambda h5: h5["/imu/pelvis/gyr_S"].attrs.__setitem__("unit", "deg/s"), "/imu/pelvis/gyr_S", "expected 'rad/s'"),
    ("missing_unit", lambda h5: h5["/gnss/sigma_hor_m"].attrs.__delitem__("unit"), "/gnss/sigma_hor_m", "missing unit attribute"),
    ("nan_gyro", lambda h5: _set_row(h5, "/imu/pelvis/gyr_S", 7, np.nan), "/imu/pelvis/gyr_S", "NaN at sample 7"),
    ("inf_lat", lambda h5: _set_row(h5, "/gnss/lat_deg", 4, np.inf), "/gnss/lat_deg", "inf at epoch 4"),
    ("nan_truth", lambda h5: _set_row(h5, "/truth/segments/pelvis/p_L", 11, np.nan), "/truth/segments/pelvis/p_L", "NaN at sample 11"),
    ("nan_velocity_valid", lambda h5: _set_row(h5, "/gnss/vel_enu_mps", 5, np.nan), "/gnss/vel_enu_mps", "NaN at epoch 5"),
    ("nan_velocity_no_flags", lambda h5: h5.__delitem__("/gnss/vel_valid"), "/gnss/vel_enu_mps", "NaN at epoch 3"),
    ("repeated_time", lambda h5: _set_row(h5, "/imu/pelvis/t_s", 17, h5["/imu/pelvis/t_s"][16]), "/imu/pelvis/t_s", "not strictly increasing at sample 17"),
    ("decreasing_gnss_time", lambda h5: _set_row(h5, "/gnss/t_s", 9, 0.0), "/gnss/t_s", "not strictly increasing at sample"),
    ("decreasing_truth_time", lambda h5: _set_row(h5, "/truth/t_s", 100, 0.1), "/truth/t_s", "not strictly increasing at sample 100"),
    ("unknown_segment", lambda h5: h5["/imu/pelvis"].attrs.__setitem__("segment", "head"), "/imu/pelvis@segment", "unknown segment 'head'"),
    ("unknown_antenna_segment", lambda h5: h5["/gnss"].attrs.__setitem__("antenna_segment", "helmet"), "/gnss@antenna_segment", "unknown segment"),
    ("unknown_truth_segment", lambda h5: h5.move("/truth/segments/foot_l", "/truth/segments/arm_l"), "/truth/segments/arm_l", "unknown segment"),
    ("unknown_foot", lambda h5: h5.move("/contacts/in_contact/foot_r", "/contacts/in_contact/hand_r"), "/contacts/in_contact/hand_r", "unknown foot"),
    ("short_gyro", lambda h5: _replace(h5, "/imu/pelvis/gyr_S", h5["/imu/pelvis/gyr_S"][:-1]), "/imu/pelvis/gyr_S", "length 1499 along axis 0 does not match /imu/pelvis/t_s (1500)"),
    ("short_sigma", lambda h5: _replace(h5, "/gnss/sigma_vert_m", h5["/gnss/sigma_vert_m"][:-2]), "/gnss/sigma_vert_m", "does not match /gnss/t_s"),
    ("short_truth_bias", lambda h5: _replace(h5, "/truth/gyro_bias_S/foot_l", h5["/truth/gyro_bias_S/foot_l"][:-1]), "/truth/gyro_bias_S/foot_l", "does not match /truth/t_s"),
    ("short_contact", lambda h5: _replace(h5, "/contacts/in_contact/foot_l", np.zeros(119, bool)), "/contacts/in_contact/foot_l", "does not match /contacts/t_s"),
    ("non_unit_truth_quat", lambda h5: _set_row(h5, "/truth/sensors/pelvis/q_L", 3, h5["/truth/sensors/pelvis/q_L"][3] * (1 + 1e-5)), "/truth/sensors/pelvis/q_L", "not unit norm at sample 3"),
    ("non_unit_mount_quat", lambda h5: _replace(h5, "/calibration/mounts/foot_l/q_BS", [1.0, 0.0, 0.0, 0.01]), "/calibration/mounts/foot_l/q_BS", "not unit norm"),
    ("fix_quality_9", lambda h5: _set_row(h5, "/gnss/fix_quality", 2, 9), "/gnss/fix_quality", "invalid fix quality 9 at epoch 2"),
    ("fix_quality_overflow", lambda h5: _replace(h5, "/gnss/fix_quality", np.full(25, 300, np.int16)), "/gnss/fix_quality", "outside the int8 range"),
    ("clock_source", lambda h5: h5["/clocks/receiver"].attrs.__setitem__("source", "gps"), "/clocks/receiver@source", "unknown clock source 'gps'"),
    ("clock_offset_nan", lambda h5: h5["/clocks/receiver"].attrs.__setitem__("offset_s", np.nan), "/clocks/receiver@offset_s", "must be finite"),
    ("sigma_source", lambda h5: h5["/gnss"].attrs.__setitem__("sigma_source", "guess"), "/gnss@sigma_source", "unknown sigma_source 'guess'"),
    ("metadata_not_json", lambda h5: h5.attrs.__setitem__("metadata", "{oops"), "/@metadata", "not valid JSON"),
    ("metadata_not_object", lambda h5: h5.attrs.__setitem__("metadata", "[1, 2]"), "/@metadata", "expected an object"),
    ("height_in_cm", lambda h5: h5["/subject"].attrs.__setitem__("height_m", 183.0), "/subject@height_m", "outside [0.5, 2.5] m"),
    ("unknown_length_key", lambda h5: h5["/subject/segment_lengths_m"].attrs.__setitem__("arm", 0.3), "/subject/segment_lengths_m@arm", "unknown segment length 'arm'"),
    ("latitude_range", lambda h5: h5["/reference"].attrs.__setitem__("lat_deg", 95.0), "/reference@lat_deg", "outside [-90, 90]"),
    ("gnss_latitude_range", lambda h5: _set_row(h5, "/gnss/lat_deg", 0, -91.0), "/gnss/lat_deg", "outside [-90, 90] at epoch 0"),
    ("receiver_without_name", lambda h5: h5["/receiver_imu"].attrs.__delitem__("name"), "/receiver_imu@name", "missing attribute"),
    ("calibration_reversed", lambda h5: h5["/calibration"].attrs.__setitem__("t_end_s", 0.0), "/calibration@t_end_s", "before it starts"),
    ("mount_without_stream", lambda h5: h5.copy("/calibration/mounts/foot_l", "/calibration/mounts/foot_r"), "/calibration/mounts/foot_r", "not an IMU stream"),
    ("phase_columns", lambda h5: _replace(h5, "/truth/phases/end_s", [1.0]), "/truth/phases", "differ in length"),
    ("neither_imu_nor_gnss", _drop_all_sources, "/imu", "neither IMU streams nor GNSS"),
]


@functools.lru_cache(maxsize=1)
def _valid_file_bytes() -> bytes:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "valid.h5"
        write_session(full_session(), path)
        return path.read_bytes()


def _assert_clean_error(err: InputError, file_name: str, field: str | None = None, part: str | None = None) -> None:
    text = str(err)
    assert "\n" not in text, text
    assert file_name in text, text
    if field is not None:
        assert f": {field}: " in text, text
        assert err.field == field
    if part is not None:
        assert part in text, text


@pytest.mark.parametrize("case", MALFORMED, ids=[c[0] for c in MALFORMED])
def test_malformed_file_gives_one_line_error_naming_file_and_path(tmp_path, case):
    _, mutate, field, part = case
    path = tmp_path / "walk.h5"
    path.write_bytes(_valid_file_bytes())
    with h5py.File(path, "r+") as h5:
        mutate(h5)
    with pytest.raises(InputError) as info:
        read_session(path)
    _assert_clean_error(info.value, "walk.h5", field, part)


def test_the_valid_file_itself_reads(tmp_path):
    """The base of the malformed cases is valid: each failure above is due to its mutation."""
    path = tmp_path / "walk.h5"
    path.write_bytes(_valid_file_bytes())
    assert_same(read_session(path), full_session())


def test_not_hdf5_missing_directory_and_truncated(tmp_path):
    text = tmp_path / "notes.h5"
    text.write_text("time,acc\n0,1\n")
    with pytest.raises(InputError) as info:
        read_session(text)
    _assert_clean_error(info.value, "notes.h5", part="not an HDF5 file")

    with pytest.raises(InputError) as info:
        read_session(tmp_path / "absent.h5")
    _assert_clean_error(info.value, "absent.h5", part="no such file")

    with pytest.raises(InputError) as info:
        read_session(tmp_path)
    _assert_clean_error(info.value, str(tmp_path), part="is a directory")

    data = _valid_file_bytes()
    for frac in (0.0, 0.02, 0.5, 0.99):
        cut = tmp_path / f"cut{frac}.h5"
        cut.write_bytes(data[: int(frac * len(data))])
        with pytest.raises(InputError) as info:
            read_session(cut)
        _assert_clean_error(info.value, cut.name)


def test_corrupt_compressed_chunk_is_detected_by_checksum(tmp_path):
    path = tmp_path / "walk.h5"
    path.write_bytes(_valid_file_bytes())
    with h5py.File(path, "r") as h5:
        offset = h5["/imu/pelvis/gyr_S"].id.get_chunk_info(0).byte_offset
    raw = bytearray(path.read_bytes())
    raw[offset + 100] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(InputError) as info:
        read_session(path)
    _assert_clean_error(info.value, "walk.h5", "/imu/pelvis/gyr_S", "corrupt")


# ----------------------------------------------------------------------------------------
# in-memory validation (the writer refuses what the reader would refuse)
# ----------------------------------------------------------------------------------------
def _keep_rows(obj, fields, n: int) -> None:
    """Keep the first ``n`` rows of every per-sample array of a stream."""
    for f in fields:
        value = getattr(obj, f.name)
        if value is not None and f.shape[0] in ("N", "M"):
            setattr(obj, f.name, np.asarray(value)[:n])


def _with(session: Session, fn) -> Session:
    fn(session)
    return session


IN_MEMORY = [
    ("key_name_mismatch", lambda s: s.imus.__setitem__("thigh", s.imus["pelvis"]), "/imu/thigh", "differs from its key"),
    ("slash_in_name", lambda s: s.clocks.__setitem__("a/b", ClockInfo()), "/clocks", "invalid name 'a/b'"),
    ("mount_unknown", lambda s: s.calibration.mounts.__setitem__("foot_r", s.calibration.mounts["pelvis"]), "/calibration/mounts/foot_r", "not an IMU stream"),
    ("metadata_object", lambda s: s.metadata.__setitem__("obj", object()), "/@metadata", "not JSON serialisable"),
    ("phase_reversed", lambda s: s.truth.phases.append((3.0, 2.0, "run")), "/truth/phases[2]", "before it starts"),
    ("partial_truth_gnss", lambda s: setattr(s.truth, "gnss_antenna_v_L", None), "/truth/gnss_antenna_v_L", "missing"),
    ("ragged", lambda s: setattr(s.imus["pelvis"], "acc_S", [[1.0, 2.0], [3.0]]), "/imu/pelvis/acc_S", "not an array"),
    ("one_sample", lambda s: _keep_rows(s.imus["foot_l"], layout.IMU_FIELDS, 1), "/imu/foot_l/t_s", "at least 2"),
    ("no_epochs", lambda s: _keep_rows(s.gnss, layout.GNSS_FIELDS, 0), "/gnss/t_s", "no epochs"),
    ("quality_text", lambda s: setattr(s.clocks["receiver"], "quality", "good"), "/clocks/receiver@quality", "must be a real number"),
    ("bool_as_float", lambda s: setattr(s.imus["pelvis"], "gyr_S", np.ones((1500, 3), bool)), "/imu/pelvis/gyr_S", "not numeric"),
]


@pytest.mark.parametrize("case", IN_MEMORY, ids=[c[0] for c in IN_MEMORY])
def test_writer_refuses_invalid_sessions_and_writes_nothing(tmp_path, case):
    _, mutate, field, part = case
    s = _with(full_session(), mutate)
    path = tmp_path / "bad.h5"
    with pytest.raises(InputError) as info:
        write_session(s, path)
    _assert_clean_error(info.value, "bad.h5", field, part)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError) as info:
        validate_session(s)
    _assert_clean_error(info.value, "<memory>", field, part)


# ----------------------------------------------------------------------------------------
# atomic writes
# ----------------------------------------------------------------------------------------
def test_refuses_to_overwrite_unless_asked(tmp_path):
    path = tmp_path / "s.h5"
    write_session(minimal_session(), path)
    before = path.read_bytes()
    with pytest.raises(InputError) as info:
        write_session(full_session(), path)
    _assert_clean_error(info.value, "s.h5", part="exists")
    assert path.read_bytes() == before
    write_session(full_session(), path, overwrite=True)
    assert_same(read_session(path), full_session())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]


def test_exception_mid_write_leaves_previous_file_intact(tmp_path, monkeypatch):
    path = tmp_path / "s.h5"
    write_session(minimal_session(), path)
    before = path.read_bytes()
    real = h5py.Group.create_dataset
    calls = {"n": 0}

    def failing(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 6:
            raise RuntimeError("disk on fire")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", failing)
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_session(full_session(), path, overwrite=True)
    assert calls["n"] == 6
    # an I/O error (e.g. a full disk) becomes a one-line InputError, same guarantees
    def disk_full(self, *args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(h5py.Group, "create_dataset", disk_full)
    with pytest.raises(InputError) as info:
        write_session(full_session(), path, overwrite=True)
    _assert_clean_error(info.value, "s.h5", part="writing failed")
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert_same(read_session(path), minimal_session())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]


_KILL_SCRIPT = """
import os, signal, sys
import h5py
from gnssmocap.io.session_h5 import read_session, write_session
source, target = sys.argv[1], sys.argv[2]
session = read_session(source)
real = h5py.Group.create_dataset
calls = [0]
def killing(self, *args, **kwargs):
    calls[0] += 1
    if calls[0] == 8:
        os.kill(os.getpid(), signal.SIGKILL)
    return real(self, *args, **kwargs)
h5py.Group.create_dataset = killing
write_session(session, target, overwrite=True)
"""


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs POSIX signals")
def test_killed_writer_leaves_previous_file_readable(tmp_path):
    source = tmp_path / "source.h5"
    target = tmp_path / "target.h5"
    write_session(full_session(), source)
    write_session(minimal_session(), target)
    before = target.read_bytes()
    proc = subprocess.run([sys.executable, "-c", _KILL_SCRIPT, str(source), str(target)], capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    assert target.read_bytes() == before
    assert_same(read_session(target), minimal_session())
    # a killed process cannot clean up: what it leaves is one hidden temporary file
    leftovers = sorted(p.name for p in tmp_path.iterdir() if p.name not in ("source.h5", "target.h5"))
    assert len(leftovers) == 1 and leftovers[0].startswith(".target.h5.") and leftovers[0].endswith(".tmp")


def test_atomic_path_permissions_and_errors(tmp_path):
    path = tmp_path / "x.bin"
    with atomic_path(path) as tmp:
        assert tmp.parent == tmp_path and tmp != path
        tmp.write_bytes(b"hello")
        assert not path.exists()
    assert path.read_bytes() == b"hello"
    mask = os.umask(0)
    os.umask(mask)
    assert (path.stat().st_mode & 0o777) == (0o666 & ~mask)
    with pytest.raises(InputError, match="exists"):
        with atomic_path(path):
            pass
    with pytest.raises(InputError, match="does not exist"):
        with atomic_path(tmp_path / "no" / "x.bin"):
            pass
    if os.geteuid() != 0:  # root may write anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        with pytest.raises(InputError, match="cannot create a file"):
            with atomic_path(locked / "x.bin"):
                pass
        locked.rmdir()
    with pytest.raises(ValueError, match="boom"):
        with atomic_path(path, overwrite=True) as tmp:
            tmp.write_bytes(b"partial")
            raise ValueError("boom")
    assert path.read_bytes() == b"hello"
    assert [p.name for p in tmp_path.iterdir()] == ["x.bin"]


# ----------------------------------------------------------------------------------------
# fuzzing: a damaged file gives InputError (or reads), never anything else
# ----------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def _object_paths() -> tuple[list[str], list[str]]:
    """(all group/dataset paths, dataset paths) of the valid file."""
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "v.h5"
        path.write_bytes(_valid_file_bytes())
        objects: list[str] = []
        datasets: list[str] = []

        def visit(name: str, obj) -> None:
            objects.append("/" + name)
            if isinstance(obj, h5py.Dataset):
                datasets.append("/" + name)

        with h5py.File(path, "r") as h5:
            h5.visititems(visit)
    return objects, datasets


@functools.lru_cache(maxsize=1)
def _structure_offsets() -> np.ndarray:
    """Byte offsets of the valid file that are not raw dataset data (headers, B-trees, heaps).

    Flipping these exercises the HDF5 structure parsing rather than the data checksums.
    """
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "v.h5"
        path.write_bytes(_valid_file_bytes())
        mask = np.ones(path.stat().st_size, bool)

        def visit(name: str, obj) -> None:
            if not isinstance(obj, h5py.Dataset):
                return
            if obj.chunks:
                for i in range(obj.id.get_num_chunks()):
                    info = obj.id.get_chunk_info(i)
                    mask[info.byte_offset : info.byte_offset + info.size] = False
            elif obj.id.get_offset() is not None:
                mask[obj.id.get_offset() : obj.id.get_offset() + obj.id.get_storage_size()] = False

        with h5py.File(path, "r") as h5:
            h5.visititems(visit)
    return np.flatnonzero(mask)


_REPLACEMENTS = {
    "int": lambda a: np.zeros(a.shape, np.int32),
    "float32": lambda a: np.zeros(a.shape, np.float32),
    "string": lambda a: np.array(["x"] * max(1, a.shape[0] if a.ndim else 1), dtype=h5py.string_dtype()),
    "scalar": lambda a: np.float64(1.0),
    "short": lambda a: np.zeros((2,), np.float64),
    "longer": lambda a: np.zeros((a.shape[0] + 1,) + a.shape[1:] if a.ndim else (2,), np.float64),
    "3d": lambda a: np.zeros((2, 2, 2)),
    "bool": lambda a: np.zeros(a.shape, bool),
    "nan": lambda a: np.full(a.shape, np.nan),
}


def _mutation():
    size = len(_valid_file_bytes())
    objects, datasets = _object_paths()
    structure = _structure_offsets()
    position = st.one_of(
        st.integers(0, len(structure) - 1).map(lambda i: int(structure[i])), st.integers(0, size - 1)
    )
    return st.one_of(
        st.tuples(st.just("truncate"), st.integers(0, size - 1)),
        st.tuples(st.just("flip"), st.lists(st.tuples(position, st.integers(1, 255)), min_size=1, max_size=8)),
        st.tuples(st.just("delete"), st.sampled_from(objects)),
        st.tuples(st.just("replace"), st.tuples(st.sampled_from(datasets), st.sampled_from(sorted(_REPLACEMENTS)))),
    )


def _apply(path: Path, mutation) -> None:
    kind, arg = mutation
    data = _valid_file_bytes()
    if kind == "truncate":
        path.write_bytes(data[:arg])
    elif kind == "flip":
        raw = bytearray(data)
        for pos, xor in arg:
            raw[pos] ^= xor
        path.write_bytes(bytes(raw))
    else:
        path.write_bytes(data)
        with h5py.File(path, "r+") as h5:
            if kind == "delete":
                del h5[arg]
            else:
                target, how = arg
                old = h5[target][()]
                unit = h5[target].attrs.get("unit")
                del h5[target]
                ds = h5.create_dataset(target, data=_REPLACEMENTS[how](np.asarray(old)))
                if unit is not None:
                    ds.attrs["unit"] = unit


@pytest.mark.slow
@settings(
    max_examples=300,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(mutation=st.deferred(_mutation))
def test_fuzzed_files_give_input_error_or_read(tmp_path, mutation):
    path = tmp_path / "fuzz.h5"
    _apply(path, mutation)
    try:
        session = read_session(path)
    except InputError as err:
        _assert_clean_error(err, "fuzz.h5")
    else:
        assert isinstance(session, Session)
        validate_session(session)  # what was read is a valid session
    finally:
        path.unlink(missing_ok=True)


def test_writer_uses_no_variable_length_strings(tmp_path):
    """Variable-length strings live in the HDF5 global heap, whose corruption can hang the HDF5
    library on read (found by the fuzz test); the writer stores fixed-length UTF-8 only."""
    path = tmp_path / "s.h5"
    write_session(full_session(), path)
    seen: list[str] = []

    def check(name: str, obj) -> None:
        for key in obj.attrs:
            info = h5py.check_string_dtype(obj.attrs.get_id(key).dtype)
            if info is not None:
                seen.append(f"{name}@{key}")
                assert info.length is not None, f"{name}@{key} is variable-length"
        if isinstance(obj, h5py.Dataset) and h5py.check_string_dtype(obj.dtype) is not None:
            seen.append(name)
            assert h5py.check_string_dtype(obj.dtype).length is not None, name

    with h5py.File(path, "r") as h5:
        check("/", h5)
        h5.visititems(check)
    assert "truth/phases/label" in seen and "imu/pelvis@segment" in seen and "/@metadata" in seen


def test_cli_module_is_registered():
    from gnssmocap.cli import COMMAND_MODULES

    assert "info" in COMMAND_MODULES


def test_docs_name_every_dataset_and_attribute():
    """docs/session-format.md documents every dataset of the layout and every attribute name."""
    doc = (REPO / "docs" / "session-format.md").read_text()
    names = {v.name for v in vars(layout).values() if isinstance(v, layout.Field) and not v.name.startswith("<")}
    names |= {v for k, v in vars(layout).items() if k.startswith("ATTR_")}
    names |= {v for k, v in vars(layout).items() if k.startswith("GROUP_")}
    missing = sorted(n for n in names if f"`{n}" not in doc and f"/{n}" not in doc and f"@{n}" not in doc)
    assert missing == []
    for unit in {v.unit for v in vars(layout).values() if isinstance(v, layout.Field) and v.unit}:
        assert f"`{unit}`" in doc, unit


def test_docs_h5py_example_runs(tmp_path, monkeypatch):
    """The plain-h5py reading example of docs/session-format.md works on a written file."""
    import re

    doc = (REPO / "docs" / "session-format.md").read_text()
    code = re.search(r"```python\n(.*?)```", doc, re.S).group(1)
    write_session(full_session(), tmp_path / "walk.h5")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "session-format.md", "exec"), scope)
    np.testing.assert_array_equal(scope["t_session"], full_session().imus["pelvis"].t_s)
    np.testing.assert_allclose(scope["t_gnss"], full_session().gnss.t_s + 0.3125)
    assert scope["segment"] == "pelvis"


def test_read_without_truth_leaves_only_the_truth_out(tmp_path):
    """``truth=False`` (what an estimate reads) gives the same session without its ground
    truth, and does not read the truth group at all: a malformed truth does not stop it."""
    path = tmp_path / "walk.h5"
    path.write_bytes(_valid_file_bytes())
    r = read_session(path, truth=False)
    assert r.truth is None
    assert_same(r, dataclasses.replace(full_session(), truth=None))
    with h5py.File(path, "r+") as h5:
        del h5["/truth/sensors/foot_l/q_L"]
    with pytest.raises(InputError, match="/truth/sensors/foot_l/q_L"):
        read_session(path)
    assert read_session(path, truth=False).truth is None
