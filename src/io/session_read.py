"""Reading a session: an HDF5 session file (format v1) into a validated ``Session``.

Structural checks (presence, HDF5 object type, dtype kind, ``unit``, stored data) happen
while reading; the value checks are ``gnssmocap.io.session_check.validate_session``'s.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gnssmocap.errors import InputError
from gnssmocap.io import layout as lay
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
from gnssmocap.io.session_check import _attr_path, _brief, _Check, _join, validate_session

def read_session(path: str | os.PathLike, truth: bool = True) -> Session:
    """Read and validate an HDF5 session file (format v1).

    Raises ``InputError`` with a one-line message naming the file and the path inside it
    for every kind of bad input (see the module docstring); never another exception for a
    bad file. ``truth=False`` leaves the ground truth (``/truth``) unread and unchecked
    (``session.truth`` is None): an estimate does not use it, and a simulated session's truth
    is the larger part of the file.
    """
    name = str(path)
    p = Path(path)
    if not p.exists():
        raise InputError("no such file", file=name)
    if p.is_dir():
        raise InputError("is a directory, not a session file", file=name)
    try:
        h5 = h5py.File(p, "r")
    except OSError as err:
        raise InputError(f"not an HDF5 file, or truncated or corrupt ({_brief(err)})", file=name) from None
    try:
        session = _Reader(h5, name).session(truth=truth)
    finally:
        with contextlib.suppress(Exception):
            h5.close()
    validate_session(session, name)
    session.source_path = name
    return session



class _Reader:
    """Reads the groups of ``gnssmocap.io.layout`` into session dataclasses.

    Structural checks happen here (presence, HDF5 object type, dtype kind, ``unit``, that a
    dataset's data are all stored); value checks are ``validate_session``'s.
    """

    def __init__(self, h5: h5py.File, file: str):
        self.h5 = h5
        self.c = _Check(file)

    @contextlib.contextmanager
    def guard(self, path: str) -> Iterator[None]:
        """Turn any failure of the HDF5 library on a corrupt file into an ``InputError``.

        Only h5py calls run inside; a corrupt file can make them raise almost anything
        (OSError, KeyError, ValueError, RuntimeError, MemoryError, ...).
        """
        try:
            yield
        except InputError:
            raise
        except Exception as err:  # noqa: BLE001 - see docstring
            self.c.fail(path, f"unreadable, the file is corrupt ({type(err).__name__}: {_brief(err)})")

    # --- objects -------------------------------------------------------------------------
    def group(self, path: str, *, required: bool = True) -> h5py.Group | None:
        with self.guard(path):
            obj = self.h5.get(path)
            is_group = isinstance(obj, h5py.Group)
        if obj is None:
            if required:
                self.c.fail(path, "missing group")
            return None
        if not is_group:
            self.c.fail(path, "is a dataset, expected a group")
        return obj

    def children(self, group: h5py.Group, path: str) -> list[str]:
        with self.guard(path):
            return [str(k) for k in group.keys()]

    def child_group(self, group: h5py.Group, path: str, key: str) -> h5py.Group:
        cpath = _join(path, key)
        with self.guard(cpath):
            obj = group.get(key)
            is_group = isinstance(obj, h5py.Group)
        if not is_group:
            self.c.fail(cpath, "is a dataset, expected a group" if obj is not None else "missing group")
        return obj

    def dataset(
        self,
        group: h5py.Group,
        group_path: str,
        fld: lay.Field,
        *,
        name: str | None = None,
        required: bool | None = None,
    ) -> np.ndarray | None:
        """Read one dataset of ``group``; check dtype kind, unit and stored size before reading."""
        key = name or fld.name
        path = _join(group_path, key)
        required = not fld.optional if required is None else required
        with self.guard(path):
            obj = group.get(key)
            if obj is None:
                if required:
                    self.c.fail(path, "missing dataset")
                return None
            if not isinstance(obj, h5py.Dataset):
                self.c.fail(path, "is a group, expected a dataset")
            shape, dtype = obj.shape, obj.dtype
            unit = obj.attrs.get(lay.ATTR_UNIT) if lay.ATTR_UNIT in obj.attrs else None
        if shape is None:
            self.c.fail(path, "empty dataset (null dataspace)")
        self.c.shape(path, shape, fld, {})  # rank and fixed sizes before reading anything
        self._check_dtype(path, dtype, fld)
        if fld.unit is not None:
            if unit is None:
                self.c.fail(path, f"missing unit attribute (expected {fld.unit!r})")
            unit = self._as_str(_attr_path(path, lay.ATTR_UNIT), unit)
            if unit != fld.unit:
                self.c.fail(path, f"unit is {unit!r}, expected {fld.unit!r}")
        with self.guard(path):
            self._check_stored(path, obj)
            if fld.kind == "str":
                data = obj.asstr()[()] if h5py.check_string_dtype(dtype) else obj[()]
                items = [s.decode("utf-8") if isinstance(s, bytes) else str(s) for s in np.ravel(data)]
                data = np.array(items, dtype=object)
            else:
                data = np.asarray(obj[()])
        # storage dtype (float64, int8, uint8, bool, str objects) with range checks
        return self.c.array(path, data, fld, {})

    def _check_dtype(self, path: str, dtype: np.dtype, fld: lay.Field) -> None:
        kind = dtype.kind
        if fld.kind in ("time", "float64"):
            if kind != "f" or dtype.itemsize != 8:
                self.c.fail(path, f"dtype {dtype}, expected float64")
        elif fld.kind == "float":
            if kind != "f":
                self.c.fail(path, f"dtype {dtype}, expected a floating-point type (float64)")
        elif fld.kind in ("int8", "uint8"):
            if kind not in "iu":
                self.c.fail(path, f"dtype {dtype}, expected an integer type ({fld.kind})")
        elif fld.kind == "bool":
            if kind not in "biu":
                self.c.fail(path, f"dtype {dtype}, expected boolean")
        elif fld.kind == "str":
            if h5py.check_string_dtype(dtype) is None and kind != "S":
                self.c.fail(path, f"dtype {dtype}, expected strings")

    def _check_stored(self, path: str, obj: h5py.Dataset) -> None:
        """Refuse datasets whose data are not all in the file (truncated or corrupt sizes).

        Also keeps a corrupted dataspace from making us allocate absurd amounts of memory.
        """
        if obj.size == 0:
            return
        layout = obj.id.get_create_plist().get_layout()
        if layout == h5py.h5d.CONTIGUOUS:
            if obj.id.get_storage_size() < obj.size * obj.dtype.itemsize:
                self.c.fail(path, "data missing from the file (truncated or corrupt)")
        elif layout == h5py.h5d.CHUNKED:
            chunks = obj.chunks
            expected = int(np.prod([-(-n // c) for n, c in zip(obj.shape, chunks, strict=True)], dtype=np.int64))
            if obj.id.get_num_chunks() < expected:
                self.c.fail(path, "data chunks missing from the file (truncated or corrupt)")

    # --- attributes ----------------------------------------------------------------------
    def _as_str(self, path: str, value: Any) -> str:
        if isinstance(value, (bytes, np.bytes_)):
            try:
                value = bytes(value).decode("utf-8")
            except UnicodeDecodeError:
                self.c.fail(path, "string attribute is not valid UTF-8")
        if not isinstance(value, str):
            self.c.fail(path, f"must be a string, got {type(value).__name__} {value!r:.60}")
        return value

    def attr(self, obj: h5py.HLObject, obj_path: str, key: str, kind: str, *, required: bool = True) -> Any:
        """Attribute ``key`` of ``obj`` as ``str`` or a Python number (``kind``: 'str'|'num')."""
        path = _attr_path(obj_path, key)
        with self.guard(path):
            present = key in obj.attrs
            value = obj.attrs[key] if present else None
        if not present:
            if required:
                self.c.fail(path, "missing attribute")
            return None
        if kind == "str":
            return self._as_str(path, value)
        if isinstance(value, np.ndarray) and value.shape in ((), (1,)):
            value = value.reshape(()).item()
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.c.fail(path, f"must be a number, got {type(value).__name__} {value!r:.60}")
        return value

    def attrs_numbers(self, obj: h5py.HLObject, obj_path: str) -> dict[str, Any]:
        with self.guard(obj_path):
            keys = [str(k) for k in obj.attrs.keys()]
        return {k: self.attr(obj, obj_path, k, "num") for k in keys}

    # --- session -------------------------------------------------------------------------
    def session(self, truth: bool = True) -> Session:
        root = self.group("/")
        fmt = self.attr(root, "/", lay.ATTR_FORMAT, "str")
        if fmt != lay.FORMAT_NAME:
            self.c.fail(_attr_path("/", lay.ATTR_FORMAT), f"is {fmt!r}, expected {lay.FORMAT_NAME!r}")
        version = self.attr(root, "/", lay.ATTR_FORMAT_VERSION, "num")
        if version != lay.FORMAT_VERSION:
            self.c.fail(
                _attr_path("/", lay.ATTR_FORMAT_VERSION),
                f"unsupported format_version {version!r} (this gnssmocap reads version {lay.FORMAT_VERSION})",
            )
        metadata: dict[str, Any] = {}
        text = self.attr(root, "/", lay.ATTR_METADATA, "str", required=False)
        if text is not None:
            try:
                metadata = json.loads(text)
            except ValueError as err:
                self.c.fail(_attr_path("/", lay.ATTR_METADATA), f"not valid JSON ({err})")
            if not isinstance(metadata, dict):
                kind = type(metadata).__name__
                self.c.fail(_attr_path("/", lay.ATTR_METADATA), f"JSON is a {kind}, expected an object")

        return Session(
            imus=self.imus(),
            subject=self.subject(),
            calibration=self.calibration(),
            gnss=self.gnss(),
            receiver_imu=self.receiver_imu(),
            contacts=self.contacts(),
            truth=self.truth() if truth else None,
            reference=self.reference(),
            clocks=self.clocks(),
            metadata=metadata,
        )

    def subject(self) -> Subject:
        g = self.group(lay.GROUP_SUBJECT)
        height = self.attr(g, lay.GROUP_SUBJECT, lay.ATTR_HEIGHT_M, "num")
        gl = self.group(lay.GROUP_SEGMENT_LENGTHS, required=False)
        lengths = self.attrs_numbers(gl, lay.GROUP_SEGMENT_LENGTHS) if gl is not None else {}
        return Subject(height_m=height, segment_lengths_m=lengths)

    def reference(self) -> Reference | None:
        p = lay.GROUP_REFERENCE
        g = self.group(p, required=False)
        if g is None:
            return None
        return Reference(
            lat_deg=self.attr(g, p, lay.ATTR_LAT_DEG, "num"),
            lon_deg=self.attr(g, p, lay.ATTR_LON_DEG, "num"),
            height_m=self.attr(g, p, lay.ATTR_HEIGHT_M, "num"),
            gravity_mps2=self.attr(g, p, lay.ATTR_GRAVITY, "num"),
        )

    def clocks(self) -> dict[str, ClockInfo]:
        g = self.group(lay.GROUP_CLOCKS)
        out: dict[str, ClockInfo] = {}
        for key in self.children(g, lay.GROUP_CLOCKS):
            path = _join(lay.GROUP_CLOCKS, key)
            gc = self.child_group(g, lay.GROUP_CLOCKS, key)
            out[key] = ClockInfo(
                offset_s=self.attr(gc, path, lay.ATTR_OFFSET_S, "num"),
                source=self.attr(gc, path, lay.ATTR_SOURCE, "str"),
                quality=self.attr(gc, path, lay.ATTR_QUALITY, "num", required=False),
            )
        return out

    def stream(self, g: h5py.Group, path: str, name: str) -> ImuStream:
        return ImuStream(
            name=name,
            segment=self.attr(g, path, lay.ATTR_SEGMENT, "str"),
            t_s=self.dataset(g, path, lay.IMU_T),
            acc_S=self.dataset(g, path, lay.IMU_ACC),
            gyr_S=self.dataset(g, path, lay.IMU_GYR),
            mag_S=self.dataset(g, path, lay.IMU_MAG),
            clock=self.attr(g, path, lay.ATTR_CLOCK, "str"),
            flags=self.dataset(g, path, lay.IMU_FLAGS),
        )

    def imus(self) -> dict[str, ImuStream]:
        g = self.group(lay.GROUP_IMU)
        out: dict[str, ImuStream] = {}
        for key in self.children(g, lay.GROUP_IMU):
            out[key] = self.stream(self.child_group(g, lay.GROUP_IMU, key), _join(lay.GROUP_IMU, key), key)
        return out

    def receiver_imu(self) -> ImuStream | None:
        p = lay.GROUP_RECEIVER_IMU
        g = self.group(p, required=False)
        if g is None:
            return None
        return self.stream(g, p, self.attr(g, p, lay.ATTR_NAME, "str"))

    def gnss(self) -> GnssData | None:
        p = lay.GROUP_GNSS
        g = self.group(p, required=False)
        if g is None:
            return None
        data = {fld.name: self.dataset(g, p, fld) for fld in lay.GNSS_FIELDS}
        return GnssData(
            **data,
            antenna_segment=self.attr(g, p, lay.ATTR_ANTENNA_SEGMENT, "str"),
            clock=self.attr(g, p, lay.ATTR_CLOCK, "str"),
            sigma_source=self.attr(g, p, lay.ATTR_SIGMA_SOURCE, "str"),
        )

    def calibration(self) -> Calibration:
        p = lay.GROUP_CALIBRATION
        g = self.group(p)
        mounts: dict[str, SensorMount] = {}
        gm = self.group(lay.GROUP_MOUNTS, required=False)
        if gm is not None:
            for key in self.children(gm, lay.GROUP_MOUNTS):
                mp = _join(lay.GROUP_MOUNTS, key)
                gs = self.child_group(gm, lay.GROUP_MOUNTS, key)
                mounts[key] = SensorMount(
                    r_B_m=self.dataset(gs, mp, lay.MOUNT_R), q_BS=self.dataset(gs, mp, lay.MOUNT_Q)
                )
        return Calibration(
            pose=self.attr(g, p, lay.ATTR_POSE, "str"),
            t_start_s=self.attr(g, p, lay.ATTR_T_START_S, "num"),
            t_end_s=self.attr(g, p, lay.ATTR_T_END_S, "num"),
            mounts=mounts,
        )

    def named_datasets(self, path: str, fld: lay.Field) -> dict[str, np.ndarray]:
        g = self.group(path)
        return {key: self.dataset(g, path, fld, name=key, required=True) for key in self.children(g, path)}

    def contacts(self) -> Contacts | None:
        p = lay.GROUP_CONTACTS
        g = self.group(p, required=False)
        if g is None:
            return None
        return Contacts(
            t_s=self.dataset(g, p, lay.CONTACTS_T),
            in_contact=self.named_datasets(lay.GROUP_CONTACTS_IN, lay.CONTACTS_FLAG),
        )

    def trajectories(self, path: str) -> dict[str, BodyTrajectory]:
        g = self.group(path)
        out: dict[str, BodyTrajectory] = {}
        for key in self.children(g, path):
            tp = _join(path, key)
            gt = self.child_group(g, path, key)
            out[key] = BodyTrajectory(**{fld.name: self.dataset(gt, tp, fld) for fld in lay.TRAJ_FIELDS})
        return out

    def truth(self) -> Truth | None:
        p = lay.GROUP_TRUTH
        g = self.group(p, required=False)
        if g is None:
            return None
        phases: list[tuple[float, float, str]] = []
        gp = self.group(lay.GROUP_TRUTH_PHASES, required=False)
        if gp is not None:
            cols = [self.dataset(gp, lay.GROUP_TRUTH_PHASES, fld) for fld in lay.PHASE_FIELDS]
            if not len(cols[0]) == len(cols[1]) == len(cols[2]):
                lengths = ", ".join(str(len(x)) for x in cols)
                self.c.fail(lay.GROUP_TRUTH_PHASES, f"start_s, end_s and label differ in length ({lengths})")
            phases = [(float(a), float(b), str(lab)) for a, b, lab in zip(*cols, strict=True)]
        go = self.group(lay.GROUP_TRUTH_CLOCK_OFFSETS, required=False)
        gb = self.group(lay.GROUP_TRUTH_BODY, required=False)
        return Truth(
            t_s=self.dataset(g, p, lay.TRUTH_T),
            segments=self.trajectories(lay.GROUP_TRUTH_SEGMENTS),
            sensors=self.trajectories(lay.GROUP_TRUTH_SENSORS),
            gyro_bias_S=self.named_datasets(lay.GROUP_TRUTH_GYRO_BIAS, lay.TRUTH_GYRO_BIAS),
            acc_bias_S=self.named_datasets(lay.GROUP_TRUTH_ACC_BIAS, lay.TRUTH_ACC_BIAS),
            contacts=self.named_datasets(lay.GROUP_TRUTH_CONTACTS, lay.TRUTH_CONTACT),
            antenna_p_L=self.dataset(g, p, lay.TRUTH_ANTENNA),
            gnss_t_s=self.dataset(g, p, lay.TRUTH_GNSS_T),
            gnss_antenna_p_L=self.dataset(g, p, lay.TRUTH_GNSS_P),
            gnss_antenna_v_L=self.dataset(g, p, lay.TRUTH_GNSS_V),
            phases=phases,
            clock_offsets_s=self.attrs_numbers(go, lay.GROUP_TRUTH_CLOCK_OFFSETS) if go is not None else {},
            body={k: float(v) for k, v in self.attrs_numbers(gb, lay.GROUP_TRUTH_BODY).items()} if gb is not None else {},
        )
