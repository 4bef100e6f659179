"""IMU imports: delimited text exports (CSV / TSV / vendor text) into ``ImuStream``s.

A vendor export is a table: an optional preamble (``// Update Rate: 100Hz``), an optional
header line with column names, then numeric rows. A **column map** (``ColumnMap``) says which
columns hold the clock (a time column and its unit, or a sample counter and the rate, or
both), the gyroscope, the accelerometer and optionally the magnetometer, each with its unit.
Presets build the map for known exports:

``xio``
    x-io Technologies NGIMU / Gait-Tracking CSV: ``Time (s)``, ``Gyroscope X (deg/s)`` ..,
    ``Accelerometer X (g)`` .., optionally ``Magnetometer X (uT)`` ..; nominal 400 Hz.
``xsens``
    Xsens MT Manager text export: preamble, then ``PacketCounter`` (uint16, wraps at
    65536), optionally ``SampleTimeFine`` (uint32 ticks of 100 us, wraps at 2^32),
    ``Acc_X`` .. (m/s^2), ``Gyr_X`` .. (rad/s), ``Mag_X`` .. (normalised to the field
    magnitude at the magnetic calibration, converted with ``ImportOptions.mag_field_uT``).
    The rate comes from ``SampleTimeFine`` when present, else from the preamble
    (``Acquisition frequency: 100 Hz``, ``Update Rate: 100.0Hz``) or the map's ``rate``.
``csv``
    any table: the ``--columns`` map, or, without one, a map inferred from header names that
    carry their unit, e.g. ``gyr_x (deg/s)``, ``Accelerometer Y [g]``, ``time (ms)``.

Units are converted to SI (session conventions, ``gnssmocap.models.frames``): acc m/s^2
(``g`` is standard gravity 9.80665 m/s^2, the unit's definition, not the local gravity),
gyro rad/s, magnetometer uT, time s.

Clock reconstruction (``reconstruct_clock``). Real exports repeat and skip samples. The
output is always a uniform grid ``t_i = t0 + i / rate`` with one row per sample *slot*:
- with a sample counter, the slot of a row is its (unwrapped) counter value;
- with time stamps only, the slot increment between two rows is the number of sample
  periods between them, ``k = round(dt / T)``, measured against a tracked clock phase so
  that stamp jitter (< T/2) does not create or swallow samples; ``T`` starts from the median
  positive interval and is refined by a robust straight-line fit ``t = t0 + slot T`` of the
  stamps (iteratively reweighted: stamps beyond 5 robust sigmas are left out of the fit);
- stamps whose jitter exceeds ``JITTERY_STAMPS`` periods (host receive times, coarse
  timers) cannot be assigned slot by slot: rows are then consecutive samples unless the
  stamps lag the clock by more than the jitter (``_assign_slots_jittery``);
- rows that repeat the previous row exactly (same stamp/counter, same values) are dropped
  (``duplicate_rows``); a repeated stamp with new values is jitter and gets the next slot;
- slots without a row (dropped samples) are filled by linear interpolation between the
  neighbouring samples and flagged (``flags = 1``); a gap longer than
  ``ClockConfig.max_gap_s`` cannot be repaired and raises ``InputError``, as does time or a
  counter running backwards (beyond jitter), or fewer than two valid rows.
The ``ClockReport`` says exactly what was done: rows read, rejected, duplicates dropped,
repeated stamps, gaps and samples interpolated, the measured rate (the fit) next to the raw
row rate ``(rows - 1) / (t_last - t_first)`` and the nominal rate, and the fit residuals.
``ImportReport.sample_of_row`` maps every line of the data section onto its output sample
(for event annotations given as row indices), ``-1`` for a rejected line.
``docs/imu-import.md`` describes the formats, the column-map syntax and the figures of the
real recordings.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.ndimage import median_filter

from gnssmocap.errors import InputError
from gnssmocap.io.session import ImuStream, Session
from gnssmocap.models.body import SEGMENTS

#: Standard gravity (m/s^2): the definition of the unit ``g`` (CGPM 1901). Not the model's
#: gravity ``frames.G_MAGNITUDE``; a still accelerometer reading 1 g reads 9.80665 m/s^2.
STANDARD_GRAVITY_MPS2 = 9.80665

#: seconds per unit of a time column (a number in a map is accepted too: ``[1e-4]``)
TIME_UNITS: dict[str, float] = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
#: rad/s per unit
GYR_UNITS: dict[str, float] = {"rad/s": 1.0, "deg/s": math.pi / 180.0, "dps": math.pi / 180.0}
#: m/s^2 per unit
ACC_UNITS: dict[str, float] = {"m/s^2": 1.0, "m/s2": 1.0, "g": STANDARD_GRAVITY_MPS2,
                               "mg": 1e-3 * STANDARD_GRAVITY_MPS2}
#: uT per unit; "normalised" (a.u., 1 = the field magnitude at calibration) is scaled by
#: ``ImportOptions.mag_field_uT``
MAG_UNITS: dict[str, float | None] = {
    "uT": 1.0,
    "nT": 1e-3,
    "mT": 1e3,
    "gauss": 100.0,
    "mgauss": 0.1,
    "normalised": None,
}
_UNIT_ALIASES: dict[str, str] = {
    "sec": "s", "second": "s", "seconds": "s", "msec": "ms", "µs": "us", "μs": "us",
    "rad/sec": "rad/s", "radps": "rad/s", "rps": "rad/s", "deg/sec": "deg/s", "°/s": "deg/s",
    "m/s/s": "m/s^2", "m/s²": "m/s^2", "ms^-2": "m/s^2", "ms-2": "m/s^2", "gee": "g",
    "µt": "uT", "μt": "uT", "ut": "uT", "microtesla": "uT", "nt": "nT", "mt": "mT",
    "gs": "gauss", "milligauss": "mgauss",
    "normalized": "normalised", "a.u.": "normalised", "au": "normalised", "arb": "normalised",
}

#: sample rates an IMU export can have (Hz); outside, the time unit or rate is wrong
PLAUSIBLE_RATE_HZ: tuple[float, float] = (0.5, 20000.0)
#: stamps whose jitter half-width exceeds this share of a period are "jittery" (host times,
#: coarse timers): slots then follow the row order, gaps only where the stamps lag by more
#: than the jitter (``_assign_slots_jittery``)
JITTERY_STAMPS = 0.45
#: the presets ``import_imu`` knows; ``auto`` picks one from the header
PRESETS: tuple[str, ...] = ("auto", "xio", "xsens", "csv")
#: segments an IMU stream may be on (``"receiver"``: the GNSS receiver's own IMU)
IMPORT_SEGMENTS: tuple[str, ...] = SEGMENTS + ("receiver",)

_DELIMITERS: dict[str, str] = {",": "comma", "\t": "tab", ";": "semicolon", "|": "pipe", " ": "space"}
_DELIMITER_NAMES: dict[str, str | None] = {v: k for k, v in _DELIMITERS.items()} | {"auto": None}

ColumnRef = str | int


def _canonical_unit(unit: str) -> str:
    u = unit.strip()
    return _UNIT_ALIASES.get(u.lower(), _UNIT_ALIASES.get(u, u))


def _lookup_unit(unit: str, table: dict, kind: str, *, file: str | None, field_name: str):
    u = _canonical_unit(unit)
    for key in table:
        if key.lower() == u.lower():
            return key
    raise InputError(f"unknown {kind} unit {unit!r} (known: {', '.join(table)})", file=file, field=field_name)


def time_unit_seconds(unit: str | float, *, file: str | None = None, field_name: str = "time unit") -> float:
    """Seconds per unit of a time column: ``s``/``ms``/``us``/``ns`` or a positive number."""
    if isinstance(unit, (int, float)) and not isinstance(unit, bool):
        value = float(unit)
    else:
        text = str(unit).strip()
        try:
            value = float(text)
        except ValueError:
            return TIME_UNITS[_lookup_unit(text, TIME_UNITS, "time", file=file, field_name=field_name)]
    if not (math.isfinite(value) and value > 0):
        raise InputError(f"time unit must be a positive number of seconds, got {unit!r}", file=file, field=field_name)
    return value


# --------------------------------------------------------------------------------------
# column map
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ColumnMap:
    """Which columns of a table hold what, and in which unit.

    Column references are header names (exact, else case-insensitive) or 0-based indices.
    The clock: ``time`` (with ``time_unit``: ``s``/``ms``/``us``/``ns`` or seconds per tick,
    and ``time_modulus`` in column units if the stamp wraps), and/or ``counter`` (an integer
    sample counter, ``counter_modulus`` if it wraps) with ``rate_hz`` when there is no time
    column. ``gyr``/``acc``/``mag``: three columns each (x, y, z of the sensor frame).
    ``delimiter``: one of ``,`` tab ``;`` ``|`` space, or None to detect it.

    Text form (``parse`` / ``to_text``), entries separated by ``;``::

        time=Time (s)[s]; gyr=1,2,3[deg/s]; acc=4,5,6[g]
        counter=PacketCounter; rate=100; gyr=Gyr_X,Gyr_Y,Gyr_Z[rad/s]; acc=Acc_X,Acc_Y,Acc_Z[m/s^2]

    keys: ``time``, ``counter``, ``gyr``, ``acc``, ``mag`` (columns, unit in brackets),
    ``rate`` (Hz), ``counter_modulus``, ``time_modulus``, ``delimiter``
    (``comma|tab|semicolon|pipe|space|auto``). Names containing ``,`` or ``;`` go in double
    quotes.
    """

    gyr: tuple[ColumnRef, ColumnRef, ColumnRef]
    acc: tuple[ColumnRef, ColumnRef, ColumnRef]
    gyr_unit: str = "rad/s"
    acc_unit: str = "m/s^2"
    time: ColumnRef | None = None
    time_unit: str | float = "s"
    time_modulus: float | None = None
    counter: ColumnRef | None = None
    counter_modulus: int | None = None
    rate_hz: float | None = None
    mag: tuple[ColumnRef, ColumnRef, ColumnRef] | None = None
    mag_unit: str = "uT"
    delimiter: str | None = None

    def __post_init__(self) -> None:
        for key in ("gyr", "acc", "mag"):
            cols = getattr(self, key)
            if cols is None:
                continue
            cols = tuple(cols)
            if len(cols) != 3:
                raise InputError(f"needs exactly 3 columns (x, y, z), got {len(cols)}", field=f"column map {key}")
            object.__setattr__(self, key, cols)
        if self.time is None and self.counter is None:
            raise InputError("needs a time column or a sample counter", field="column map time")
        if self.time is None and self.rate_hz is None:
            raise InputError("a sample counter without a time column needs rate=HZ", field="column map rate")
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise InputError(f"rate must be a positive number of Hz, got {self.rate_hz!r}", field="column map rate")
        if self.counter_modulus is not None and self.counter_modulus < 2:
            raise InputError(f"counter modulus must be >= 2, got {self.counter_modulus!r}",
                             field="column map counter_modulus")
        if self.time_modulus is not None and not (math.isfinite(self.time_modulus) and self.time_modulus > 0):
            raise InputError(f"time modulus must be positive, got {self.time_modulus!r}",
                             field="column map time_modulus")
        if self.delimiter is not None and self.delimiter not in _DELIMITERS:
            raise InputError(f"unknown delimiter {self.delimiter!r}", field="column map delimiter")
        # units are checked here so that a bad map fails before any file is read
        object.__setattr__(self, "gyr_unit", _lookup_unit(self.gyr_unit, GYR_UNITS, "gyroscope", file=None,
                                                          field_name="column map gyr"))
        object.__setattr__(self, "acc_unit", _lookup_unit(self.acc_unit, ACC_UNITS, "accelerometer", file=None,
                                                          field_name="column map acc"))
        object.__setattr__(self, "mag_unit", _lookup_unit(self.mag_unit, MAG_UNITS, "magnetometer", file=None,
                                                          field_name="column map mag"))
        time_unit_seconds(self.time_unit, field_name="column map time")

    # -- text form ------------------------------------------------------------------
    @classmethod
    def parse(cls, text: str, *, file: str | None = None) -> "ColumnMap":
        """Parse the text form (see the class docstring). Errors name ``file`` and the key."""
        kwargs: dict = {}
        entries = _split_outside_quotes(text, ";")
        if not any(e.strip() for e in entries):
            raise InputError("column map is empty", file=file, field="--columns")
        for entry in entries:
            entry = entry.strip()
            if not entry:
                continue
            key, sep, value = entry.partition("=")
            key = key.strip().lower()
            value = value.strip()
            fld = f"--columns {key or entry}"
            if not sep or not value:
                raise InputError(f"entry {entry!r} is not KEY=VALUE", file=file, field=fld)
            if key in kwargs or (key in ("gyr", "acc", "mag") and f"{key}_cols" in kwargs):
                raise InputError("given twice", file=file, field=fld)
            if key in ("time", "counter", "gyr", "acc", "mag"):
                cols_text, unit = value, None
                m = re.fullmatch(r"(.*)\[([^\[\]]*)\]\s*", value, flags=re.S)
                if m:
                    cols_text, unit = m.group(1).strip(), m.group(2).strip()
                refs = _parse_refs(cols_text, file=file, fld=fld)
                if key in ("time", "counter"):
                    if len(refs) != 1:
                        raise InputError(f"needs one column, got {len(refs)}", file=file, field=fld)
                    kwargs[key] = refs[0]
                    if unit is not None:
                        if key == "counter":
                            raise InputError("a counter has no unit (give rate=HZ)", file=file, field=fld)
                        kwargs["time_unit"] = unit
                else:
                    if len(refs) != 3:
                        raise InputError(f"needs 3 columns (x, y, z), got {len(refs)}", file=file, field=fld)
                    kwargs[key] = tuple(refs)
                    if unit is not None:
                        kwargs[f"{key}_unit"] = unit
            elif key == "rate":
                kwargs["rate_hz"] = _parse_number(value, file=file, fld=fld)
            elif key == "time_modulus":
                kwargs["time_modulus"] = _parse_number(value, file=file, fld=fld)
            elif key == "counter_modulus":
                num = _parse_number(value, file=file, fld=fld)
                if num != int(num):
                    raise InputError(f"must be an integer, got {value!r}", file=file, field=fld)
                kwargs["counter_modulus"] = int(num)
            elif key == "delimiter":
                name = value.lower()
                if name not in _DELIMITER_NAMES:
                    raise InputError(f"unknown delimiter {value!r} (known: {', '.join(_DELIMITER_NAMES)})",
                                     file=file, field=fld)
                kwargs["delimiter"] = _DELIMITER_NAMES[name]
            else:
                raise InputError(
                    f"unknown key {key!r} (known: time, counter, gyr, acc, mag, rate, "
                    "counter_modulus, time_modulus, delimiter)", file=file, field=fld)
        for key in ("gyr", "acc"):
            if key not in kwargs:
                raise InputError(f"no {key} columns given", file=file, field=f"--columns {key}")
        try:
            return cls(**kwargs)
        except InputError as err:
            raise InputError(err.detail, file=file, field=(err.field or "").replace("column map ", "--columns ")) from None

    def to_text(self) -> str:
        """The text form; ``ColumnMap.parse(m.to_text()) == m``."""

        def refs(cols) -> str:
            return ",".join(_quote_ref(c) for c in cols)

        parts = []
        if self.time is not None:
            parts.append(f"time={_quote_ref(self.time)}[{self.time_unit}]")
        if self.counter is not None:
            parts.append(f"counter={_quote_ref(self.counter)}")
        if self.rate_hz is not None:
            parts.append(f"rate={self.rate_hz:g}")
        if self.counter_modulus is not None:
            parts.append(f"counter_modulus={self.counter_modulus}")
        if self.time_modulus is not None:
            parts.append(f"time_modulus={self.time_modulus!r}")
        parts.append(f"gyr={refs(self.gyr)}[{self.gyr_unit}]")
        parts.append(f"acc={refs(self.acc)}[{self.acc_unit}]")
        if self.mag is not None:
            parts.append(f"mag={refs(self.mag)}[{self.mag_unit}]")
        if self.delimiter is not None:
            parts.append(f"delimiter={_DELIMITERS[self.delimiter]}")
        return "; ".join(parts)


def _split_outside_quotes(text: str, sep: str) -> list[str]:
    out, cur, quoted = [], [], False
    for ch in text:
        if ch == '"':
            quoted = not quoted
        if ch == sep and not quoted:
            out.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    out.append("".join(cur))
    return out


def _parse_refs(text: str, *, file: str | None, fld: str) -> list[ColumnRef]:
    if text.count('"') % 2:
        raise InputError(f"unbalanced quote in {text!r}", file=file, field=fld)
    tokens = next(csv.reader([text], skipinitialspace=True)) if text.strip() else []
    refs: list[ColumnRef] = []
    quoted = [t.strip().startswith('"') for t in _split_outside_quotes(text, ",")]
    for i, tok in enumerate(tokens):
        tok = tok.strip()
        if not tok:
            raise InputError(f"empty column reference in {text!r}", file=file, field=fld)
        if re.fullmatch(r"\d+", tok) and not (i < len(quoted) and quoted[i]):
            refs.append(int(tok))
        else:
            refs.append(tok)
    if not refs:
        raise InputError("no columns given", file=file, field=fld)
    return refs


def _quote_ref(ref: ColumnRef) -> str:
    if isinstance(ref, int):
        return str(ref)
    if re.fullmatch(r"\d+", ref) or any(c in ref for c in ',;"[]') or ref != ref.strip():
        return '"' + ref + '"'
    return ref


def _parse_number(text: str, *, file: str | None, fld: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"not a number: {text!r}", file=file, field=fld) from None
    if not math.isfinite(value) or value <= 0:
        raise InputError(f"must be a positive number, got {text!r}", file=file, field=fld)
    return value


# --------------------------------------------------------------------------------------
# table reading
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Table:
    """A numeric table read from a delimited text file.

    ``data``: (rows, columns) float64, NaN where a field is empty or not a finite number.
    ``line_numbers``: 1-based line of each data row. ``names``: header names or None.
    ``rejected_lines``: data-section lines with the wrong number of fields (dropped).
    """

    path: str
    names: tuple[str, ...] | None
    data: np.ndarray
    line_numbers: np.ndarray
    preamble: tuple[str, ...]
    delimiter: str
    decimal_comma: bool
    rejected_lines: tuple[int, ...]

    def column(self, ref: ColumnRef, *, what: str) -> int:
        """Index of a column given by name (exact, else case-insensitive) or 0-based index."""
        ncol = self.data.shape[1]
        if isinstance(ref, int):
            if 0 <= ref < ncol:
                return ref
            raise InputError(f"column index {ref} is out of range (the table has {ncol} columns, 0-based)",
                             file=self.path, field=f"{what} column {ref}")
        names = self.names or ()
        hits = [i for i, n in enumerate(names) if n == ref]
        if not hits:
            hits = [i for i, n in enumerate(names) if n.lower() == ref.lower()]
        if len(hits) == 1:
            return hits[0]
        if len(hits) > 1:
            raise InputError(f"column name {ref!r} is ambiguous (columns {hits}); use an index",
                             file=self.path, field=f"{what} column {ref!r}")
        listing = ", ".join(names[:12]) + (", ..." if len(names) > 12 else "")
        detail = f"not in the header (columns: {listing})" if names else "the file has no header; use 0-based indices"
        raise InputError(detail, file=self.path, field=f"{what} column {ref!r}")


def _split(line: str, delim: str) -> list[str]:
    return line.split() if delim == " " else line.split(delim)


def _to_float(token: str, decimal_comma: bool) -> float:
    tok = token.strip().strip('"').strip()
    if not tok:
        return math.nan
    if decimal_comma:
        tok = tok.replace(",", ".")
    v = float(tok)
    return v if math.isfinite(v) else math.nan


def _is_numeric_row(fields: list[str], decimal_comma: bool) -> bool:
    if len(fields) < 2:
        return False
    any_value = False
    for f in fields:
        s = f.strip().strip('"').strip()
        if not s:
            continue
        try:
            _to_float(s, decimal_comma)
        except ValueError:
            return False
        any_value = True
    return any_value


def read_table(path: str | Path, *, delimiter: str | None = None, scan_lines: int = 500) -> Table:
    """Read a delimited numeric table, detecting the delimiter, header and preamble.

    The data section starts at the first line that, with the same delimiter as the next
    four non-empty lines, splits into the same number (>= 2) of numeric fields. The header is
    the non-empty line just before it if it has that many fields and is not numeric; lines
    before are the preamble (kept: rates are read from it). Delimiters tried: ``,`` tab
    ``;`` ``|`` and runs of spaces; with ``;`` or tab, a decimal comma is accepted.
    """
    p = Path(path)
    name = str(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise InputError(f"cannot read: {err.strerror or err}", file=name) from None
    if b"\x00" in raw[:4096]:
        raise InputError("not a text file (NUL bytes)", file=name)
    text = raw.decode("utf-8-sig", errors="replace")
    lines = text.splitlines()
    nonempty = [i for i, ln in enumerate(lines) if ln.strip()]
    if not nonempty:
        raise InputError("the file is empty", file=name)

    candidates = [delimiter] if delimiter is not None else list(_DELIMITERS)
    best: tuple[int, int, str, bool] | None = None  # (ncols, -start, delim, decimal_comma)
    head = nonempty[: scan_lines + 5]
    for delim in candidates:
        for decimal_comma in ((False, True) if delim in (";", "\t", " ", "|") else (False,)):
            start = _find_data_start(lines, head, delim, decimal_comma)
            if start is None:
                continue
            ncols = len(_split(lines[start], delim))
            key = (ncols, -start, delim, decimal_comma)
            if best is None or (key[0], key[1]) > (best[0], best[1]):
                best = key
    if best is None:
        raise InputError("no numeric data rows found (tried delimiters , tab ; | space)", file=name)
    ncols, neg_start, delim, decimal_comma = best
    start = -neg_start

    # header: the last non-empty line before the data, if it has as many fields
    names: tuple[str, ...] | None = None
    prev = [i for i in nonempty if i < start]
    preamble_end = start
    if prev:
        h = prev[-1]
        fields = _split(lines[h], delim)
        if len(fields) == ncols and not _is_numeric_row(fields, decimal_comma):
            names = tuple(f.strip().strip('"').strip() for f in fields)
            preamble_end = h
    preamble = tuple(lines[i].strip() for i in nonempty if i < preamble_end)

    rows: list[list[float]] = []
    line_numbers: list[int] = []
    rejected: list[int] = []
    for i in range(start, len(lines)):
        ln = lines[i]
        if not ln.strip():
            continue
        fields = _split(ln, delim)
        if delim != " " and len(fields) == ncols + 1 and not fields[-1].strip():
            fields = fields[:-1]  # trailing delimiter
        if len(fields) != ncols:
            rejected.append(i + 1)
            continue
        try:
            rows.append([_to_float(f, decimal_comma) for f in fields])
        except ValueError:
            rejected.append(i + 1)
            continue
        line_numbers.append(i + 1)
    data = np.asarray(rows, dtype=float).reshape(len(rows), ncols)
    return Table(
        path=name,
        names=names,
        data=data,
        line_numbers=np.asarray(line_numbers, dtype=np.int64),
        preamble=preamble,
        delimiter=delim,
        decimal_comma=decimal_comma,
        rejected_lines=tuple(rejected),
    )


def _find_data_start(lines: list[str], nonempty: list[int], delim: str, decimal_comma: bool) -> int | None:
    for j, i in enumerate(nonempty):
        fields = _split(lines[i], delim)
        n = len(fields)
        if not _is_numeric_row(fields, decimal_comma):
            continue
        following = nonempty[j + 1 : j + 5]
        if all(
            len(_split(lines[k], delim)) == n and _is_numeric_row(_split(lines[k], delim), decimal_comma)
            for k in following
        ):
            return i
    return None


# --------------------------------------------------------------------------------------
# clock reconstruction
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ClockConfig:
    """Settings of the clock reconstruction (see the module docstring).

    max_gap_s: longest run of missing samples that is filled by interpolation (s); longer
        gaps raise InputError. 0.1 s keeps linear interpolation of gait signals (stride
        ~1 s, content < ~15 Hz) within a few samples' worth of error.
    nominal_rate_hz: the device's nominal rate (reported next to the measured one, and the
        initial period guess when given; otherwise the median positive interval is used).
    outlier_sigmas: stamps farther than this many robust sigmas (1.4826 MAD) from the
        straight-line clock fit are left out of the fit.
    phase_gain: gain of the tracked clock phase used to assign stamp-only rows to slots
        (0 < gain <= 1); small values ride out jitter, 1 trusts every stamp.
    """

    max_gap_s: float = 0.1
    nominal_rate_hz: float | None = None
    outlier_sigmas: float = 5.0
    phase_gain: float = 0.05

    def __post_init__(self) -> None:
        if not (self.max_gap_s > 0):
            raise InputError(f"max_gap_s must be > 0, got {self.max_gap_s!r}", field="max_gap_s")
        if self.nominal_rate_hz is not None and not (math.isfinite(self.nominal_rate_hz) and self.nominal_rate_hz > 0):
            raise InputError(f"nominal_rate_hz must be > 0, got {self.nominal_rate_hz!r}", field="nominal_rate_hz")
        if not (self.outlier_sigmas > 0):
            raise InputError(f"outlier_sigmas must be > 0, got {self.outlier_sigmas!r}", field="outlier_sigmas")
        if not (0 < self.phase_gain <= 1):
            raise InputError(f"phase_gain must be in (0, 1], got {self.phase_gain!r}", field="phase_gain")


@dataclass(frozen=True)
class ClockReport:
    """What the clock reconstruction did (all counts refer to data rows / output samples).

    method: ``"counter"`` (slots from a counter, rate given), ``"counter+stamps"`` (slots
        from a counter, rate from a fit of the stamps), ``"stamps"`` or ``"stamps (jittery)"``
        (jitter above ``JITTERY_STAMPS`` periods: rows taken as consecutive unless the stamps
        lag by more than the jitter). stamp_jitter_s: the measured jitter half-width.
    rows: rows given; duplicate_rows: exact repeats dropped; repeated_stamps: rows whose
        stamp/counter repeated the previous one with different values (stamps: given the
        next slot; counter: dropped, also counted in ``conflicting_counters``);
    jitter_corrected: stamp rows that came no later than the tracked clock allows and were
        given the next slot (repeated or early stamps);
    stamps_repaired: isolated stamp glitches replaced from their neighbours;
    samples: output samples; gaps: runs of missing slots; samples_interpolated: slots filled;
    longest_gap_s: the longest filled run (s).
    rate_hz: the output rate (measured by the fit, or given); rate_source: ``"fit"``,
        ``"given"``; rate_rows_hz: ``(rows - 1) / (t_last - t_first)`` of the raw stamps
        (what a reader that trusts every row would take), None without stamps;
    nominal_rate_hz: as configured. fit_residual_rms_s / fit_residual_max_s: stamps minus
        the fitted clock over the rows kept in the fit; fit_outliers: rows left out.
    t0_s / duration_s: first output time and span on the device clock.
    """

    method: str
    rows: int
    duplicate_rows: int
    repeated_stamps: int
    jitter_corrected: int
    conflicting_counters: int
    stamps_repaired: int
    samples: int
    gaps: int
    samples_interpolated: int
    longest_gap_s: float
    rate_hz: float
    rate_source: str
    rate_rows_hz: float | None
    nominal_rate_hz: float | None
    fit_residual_rms_s: float | None
    fit_residual_max_s: float | None
    fit_outliers: int
    stamp_jitter_s: float | None
    t0_s: float
    duration_s: float
    gap_list: tuple[tuple[float, int], ...] = ()  # (time of the first missing slot s, missing), first 50

    def to_dict(self) -> dict:
        d = asdict(self)
        d["gap_list"] = [list(g) for g in self.gap_list]
        return d


@dataclass(frozen=True)
class ClockSolution:
    """Output of ``reconstruct_clock``.

    t_s: (M,) uniform output times; slot_of_row: (N,) output index of each input row (a
    duplicate maps onto the sample it repeats); measured: (N,) True for the rows whose values
    are used; flags: (M,) uint8, 1 where the sample is interpolated.
    """

    t_s: np.ndarray
    slot_of_row: np.ndarray
    measured: np.ndarray
    flags: np.ndarray
    report: ClockReport

    def fill(self, values: np.ndarray) -> np.ndarray:
        """(N, k) row values -> (M, k) samples: measured rows placed, missing slots linearly
        interpolated in slot index (NaN entries of a measured row are interpolated too)."""
        values = np.asarray(values, dtype=float)
        m = len(self.t_s)
        out = np.full((m,) + values.shape[1:], np.nan)
        out[self.slot_of_row[self.measured]] = values[self.measured]
        idx = np.arange(m, dtype=float)
        flat = out.reshape(m, -1)
        for j in range(flat.shape[1]):
            ok = np.isfinite(flat[:, j])
            if ok.all():
                continue
            if ok.sum() == 0:
                continue
            flat[~ok, j] = np.interp(idx[~ok], idx[ok], flat[ok, j])
        return flat.reshape(out.shape)


def robust_line_fit(x: np.ndarray, y: np.ndarray, *, sigmas: float = 5.0, max_iter: int = 10
                    ) -> tuple[float, float, np.ndarray]:
    """Fit ``y = a + b x`` by least squares, iteratively leaving out points beyond
    ``sigmas`` robust standard deviations (1.4826 median absolute deviation) of the residual.

    Returns ``(a, b, inlier_mask)``. x is centred internally for conditioning.
    """
    x = np.asarray(x, dtype=float)
    y0 = float(y[0])
    y = np.asarray(y, dtype=float) - y0  # large clock values (device uptime) lose digits
    keep = np.ones(len(x), dtype=bool)
    xm = float(np.mean(x))
    floor = 1e-12 * max(1.0, abs(y0), float(np.max(np.abs(y))))
    a = b = 0.0
    for _ in range(max_iter):
        xc = x[keep] - xm
        b, a0 = np.polyfit(xc, y[keep], 1)
        a = a0 - b * xm
        r = y - (a + b * x)
        s = 1.4826 * float(np.median(np.abs(r[keep] - np.median(r[keep]))))
        new_keep = np.abs(r) <= sigmas * max(s, floor) + floor
        if new_keep.sum() < 2 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return float(a) + y0, float(b), keep


def _unwrap(values: np.ndarray, modulus: float) -> np.ndarray:
    d = np.diff(values)
    wraps = np.concatenate([[0.0], np.cumsum(np.where(d < -modulus / 2, modulus, 0.0))])
    return values + wraps


def _identical_rows(values: np.ndarray | None, n: int) -> np.ndarray:
    """(n-1,) True where row i+1 equals row i in every column (NaN equals NaN)."""
    if values is None or n < 2:
        return np.zeros(max(n - 1, 0), dtype=bool)
    v = np.asarray(values, dtype=float).reshape(n, -1)
    a, b = v[1:], v[:-1]
    return np.all((a == b) | (np.isnan(a) & np.isnan(b)), axis=1)


def _assign_slots(t: np.ndarray, period: float, gain: float) -> tuple[np.ndarray, int]:
    """Slot index of each stamp (first = 0) and the number of stamps that came no later
    than the tracked clock allows (repeated or early stamps, given the next slot)."""
    dt = np.diff(t)
    ratio = dt / period
    k = np.rint(ratio)
    if np.all(np.abs(ratio - k) < 0.25) and np.all(k >= 1):
        return np.concatenate([[0], np.cumsum(k.astype(np.int64))]), 0
    slots = np.zeros(len(t), dtype=np.int64)
    phase = t[0]
    forced = 0
    for i in range(1, len(t)):
        kk = int(round((t[i] - phase) / period))
        if kk < 1:
            kk = 1
            forced += 1
        slots[i] = slots[i - 1] + kk
        pred = phase + kk * period
        phase = pred + gain * (t[i] - pred)
    return slots, forced


def _stamp_jitter_s(t: np.ndarray, slots: np.ndarray) -> float:
    """Half-width of the stamp jitter (s): the 99th percentile of |residual| of the
    straight-line clock after removing the residual's slow part (running median over 51
    rows), so that drift and the steps of a wrong slot count do not count as jitter."""
    x = slots.astype(float)
    a, b, _ = robust_line_fit(x, t)
    r = t - (a + b * x)
    if len(r) < 3:
        return 0.0
    slow = median_filter(r, size=min(51, len(r) - (1 - len(r) % 2)), mode="nearest")
    return float(np.quantile(np.abs(r - slow), 0.99))


def _assign_slots_jittery(t: np.ndarray, jitter_s: float, period: float | None) -> np.ndarray:
    """Slots for stamps whose jitter exceeds what slot-by-slot rounding can handle (e.g.
    host receive times with a coarse timer).

    Rows are consecutive samples unless the stamps lag the clock by more than the jitter:
    with ``g_i = s_i - i`` the count of samples missing before row i (a non-decreasing
    integer), ``y_i = (t_i - t_0) / T - i`` estimates it up to the jitter. A moving average
    over ``w`` rows, wide enough that the jitter (uniform, half-width J: std J / sqrt(3))
    averages down to 0.1 sample, gives ``ys``; ``g`` rises by one each time ``ys`` exceeds
    its current level by 0.5 + 3 x its standard deviation (hysteresis, so that the averaged
    jitter makes no steps; the window is truncated at the ends, where the margin grows). A
    gap is thus found to within ~w/2 rows and placed at the largest stamp interval there.
    With ``period`` None the period is the median mean interval over windows much longer
    than the jitter, refined on the slots found; a steady rate of scattered single drops
    cannot be told from a slower clock without the nominal rate.
    """
    n = len(t)
    i = np.arange(n, dtype=float)
    if period is None:
        # median of the mean interval over windows much longer than the jitter: the
        # windows that hold a gap are a minority and do not move the median
        T0 = float(np.median(np.diff(t))) or float((t[-1] - t[0]) / (n - 1))
        win = int(min(n - 1, max(50, 20 * math.ceil(jitter_s / T0))))
        T = float(np.median((t[win:] - t[:-win]) / win))
    else:
        T = period
    slots = np.arange(n, dtype=np.int64)
    sigma_s = 0.1
    for _ in range(3):
        sigma_row = jitter_s / math.sqrt(3.0) / T
        w = int(min(n, max(3, math.ceil((sigma_row / sigma_s) ** 2))))
        y = (t - t[0]) / T - i
        y -= np.median(y[: max(w, 1)])  # the first rows' jitter, not t_0's alone, sets level 0
        # centred moving average, the window truncated at the ends (no padding)
        c = np.concatenate([[0.0], np.cumsum(y)])
        lo = np.clip(np.arange(n) - w // 2, 0, n)
        hi = np.clip(np.arange(n) + w // 2 + 1, 0, n)
        ys = (c[hi] - c[lo]) / (hi - lo)
        margin = 0.5 + 3 * sigma_row / np.sqrt(hi - lo)
        level = 0.0
        g = np.zeros(n, dtype=np.int64)
        steps = 0
        for k in range(n):
            if ys[k] > level + margin[k]:
                inc = math.ceil(ys[k] - level - margin[k])
                level += inc
                steps += inc
            g[k] = steps
        g = _concentrate_steps(g, np.diff(t), w)
        new = np.arange(n, dtype=np.int64) + g
        if np.array_equal(new, slots):
            break
        slots = new
        # refine the period on the slots found (the gaps no longer bias it)
        T = robust_line_fit(slots.astype(float), t)[1] if period is None else T
    return slots


def _concentrate_steps(g: np.ndarray, dt: np.ndarray, w: int) -> np.ndarray:
    """A moving average spreads one gap of m samples into m unit steps over ~w rows; put
    each cluster of steps (steps closer than w rows) at the row with the largest stamp
    interval within the cluster's reach, where the dropped samples most likely were."""
    inc = np.diff(g, prepend=0)
    at = np.where(inc > 0)[0]
    if len(at) == 0:
        return g
    out = np.zeros_like(inc)
    start = 0
    for j in range(1, len(at) + 1):
        if j == len(at) or at[j] - at[j - 1] > w:
            lo = max(1, at[start] - w // 2)
            hi = min(len(g) - 1, at[j - 1] + w // 2)
            row = lo + int(np.argmax(dt[lo - 1 : hi]))  # dt[k - 1] = t[k] - t[k - 1]
            out[row] += int(inc[at[start:j]].sum())
            start = j
    return np.cumsum(out)


def _repair_glitches(t: np.ndarray, period: float) -> tuple[np.ndarray, int]:
    """Replace isolated stamps that jump away from both neighbours (by > 3 periods) while
    the neighbours agree with each other; return the repaired stamps and how many."""
    if len(t) < 3:
        return t, 0
    mid = 0.5 * (t[:-2] + t[2:])
    bad = (np.abs(t[1:-1] - mid) > 3 * period) & (np.abs(t[2:] - t[:-2]) < 4 * period)
    if not bad.any():
        return t, 0
    t = t.copy()
    idx = np.where(bad)[0] + 1
    t[idx] = mid[idx - 1]
    return t, int(bad.sum())


def reconstruct_clock(
    *,
    stamps_s: np.ndarray | None = None,
    counter: np.ndarray | None = None,
    rate_hz: float | None = None,
    values: np.ndarray | None = None,
    counter_modulus: int | None = None,
    stamp_modulus_s: float | None = None,
    config: ClockConfig = ClockConfig(),
    file: str | None = None,
    field: str | None = None,
    row_labels: np.ndarray | None = None,
) -> ClockSolution:
    """Rebuild a uniform clock from a column of stamps (s) and/or a sample counter.

    ``values`` (N, k) are the rows' measurements, used only to recognise exact repeats.
    ``rate_hz`` is required with a counter and no stamps. ``row_labels`` (e.g. file line
    numbers) name rows in error messages. See the module docstring for the method.
    """
    if stamps_s is None and counter is None:
        raise InputError("needs time stamps or a sample counter", file=file, field=field)
    n = len(stamps_s) if stamps_s is not None else len(counter)
    labels = np.arange(1, n + 1) if row_labels is None else np.asarray(row_labels)
    what = "line" if row_labels is not None else "row"
    if n < 2:
        raise InputError(f"needs at least 2 valid samples, got {n}", file=file, field=field)
    same = _identical_rows(values, n)
    t = None
    if stamps_s is not None:
        t = np.asarray(stamps_s, dtype=float)
        if stamp_modulus_s is not None:
            t = _unwrap(t, stamp_modulus_s)
    rate_rows = None
    if t is not None and t[-1] > t[0]:
        rate_rows = float((n - 1) / (t[-1] - t[0]))

    dup = np.zeros(n, dtype=bool)
    repeated = conflicting = repaired = forced = 0
    jittery = False
    jitter: float | None = None
    if counter is not None:
        c = np.asarray(counter, dtype=float)
        frac = np.abs(c - np.rint(c))
        if np.any(frac > 1e-6):
            i = int(np.argmax(frac > 1e-6))
            raise InputError(f"sample counter is not an integer at {what} {labels[i]} ({c[i]!r})",
                             file=file, field=field)
        c = np.rint(c)
        if counter_modulus is not None:
            c = _unwrap(c, float(counter_modulus))
        if not np.ptp(c) < 1e12:
            raise InputError(f"sample counter spans {np.ptp(c):.6g} counts: not one recording", file=file,
                             field=field)
        dc = np.diff(c)
        back = np.where(dc < 0)[0]
        if len(back):
            i = int(back[0]) + 1
            hint = "" if counter_modulus else " (give counter_modulus if it wraps)"
            raise InputError(f"sample counter goes backwards at {what} {labels[i]} ({c[i - 1]:.0f} -> {c[i]:.0f})"
                             + hint, file=file, field=field)
        rep = dc == 0
        dup[1:] = rep
        conflicting = int(np.sum(rep & ~same))
        repeated = conflicting
        slots_abs = c.astype(np.int64)
    else:
        assert t is not None
        dt = np.diff(t)
        dup[1:] = (dt == 0) & same
        keep_t = t[~dup]
        dk = np.diff(keep_t)
        pos = dk[dk > 0]
        if len(pos) == 0:
            raise InputError("time stamps never increase", file=file, field=field)
        if config.nominal_rate_hz:
            period = 1.0 / config.nominal_rate_hz
        elif np.mean(dk <= 0) > 0.25:
            # coarse stamps (several rows per stamp value): the median interval is the stamp
            # resolution, not the period; the mean interval is right
            period = float((keep_t[-1] - keep_t[0]) / (len(keep_t) - 1))
        else:
            period = float(np.median(pos))
        # an isolated glitch is repaired; a lasting jump backwards (beyond jitter) is not
        keep_t, repaired = _repair_glitches(keep_t, period)
        span_slots = (float(np.max(keep_t)) - float(np.min(keep_t))) / period
        if not span_slots < 1e12:
            raise InputError(f"time stamps span {np.ptp(keep_t):.6g} s, {span_slots:.3g} sample periods: "
                             "not one recording (or a wrong time unit)", file=file, field=field)
        back_limit = max(config.max_gap_s, 2 * period)
        back = np.where(np.diff(keep_t) < -back_limit)[0]
        if len(back):
            j = np.where(~dup)[0][int(back[0]) + 1]
            raise InputError(f"time goes backwards by {keep_t[back[0]] - keep_t[back[0] + 1]:.6g} s at {what} "
                             f"{labels[j]}", file=file, field=field)
        repeated = int(np.sum(np.diff(keep_t) == 0))
        slots_rel = None
        for _ in range(2):  # assign with the guess, refit the period, assign again
            slots_rel, forced = _assign_slots(keep_t, period, config.phase_gain)
            _, b, _ = robust_line_fit(slots_rel.astype(float), keep_t, sigmas=config.outlier_sigmas)
            if not (b > 0):
                raise InputError("time stamps do not increase overall", file=file, field=field)
            period = b
        jitter = _stamp_jitter_s(keep_t, slots_rel)
        if jitter > JITTERY_STAMPS * period:
            nominal_T = 1.0 / config.nominal_rate_hz if config.nominal_rate_hz else None
            slots_rel = _assign_slots_jittery(keep_t, jitter, nominal_T)
            forced = int(np.sum(np.diff(keep_t) <= 0))
            jittery = True
        slots_abs = np.zeros(n, dtype=np.int64)
        slots_abs[~dup] = slots_rel
        # a duplicate takes the slot of the row it repeats
        for i in np.where(dup)[0]:
            slots_abs[i] = slots_abs[i - 1]
        t = t.copy()
        t[~dup] = keep_t

    measured = ~dup
    s_meas = slots_abs[measured]
    base = int(s_meas[0])
    slot_rel_all = slots_abs - base
    m_samples = int(s_meas[-1] - base + 1)

    # rate and time origin
    fit_rms = fit_max = None
    outliers = 0
    if t is not None:
        x = (s_meas - base).astype(float)
        a, b, inl = robust_line_fit(x, t[measured], sigmas=config.outlier_sigmas)
        if not (b > 0):
            raise InputError("time stamps do not increase with the sample counter", file=file, field=field)
        r = t[measured] - (a + b * x)
        fit_rms = float(np.sqrt(np.mean(r[inl] ** 2)))
        fit_max = float(np.max(np.abs(r[inl])))
        outliers = int((~inl).sum())
        period = b
        t0 = a
        rate = 1.0 / b
        rate_source = "fit"
        method = ("stamps (jittery)" if jittery else "stamps") if counter is None else "counter+stamps"
    else:
        if rate_hz is None or not rate_hz > 0:
            raise InputError("a sample counter without time stamps needs the sample rate", file=file, field=field)
        rate = float(rate_hz)
        period = 1.0 / rate
        t0 = base * period
        rate_source = "given"
        method = "counter"

    # gaps
    steps = np.diff(s_meas)
    gap_at = np.where(steps > 1)[0]
    missing = steps[gap_at] - 1
    longest = float(missing.max() * period) if len(missing) else 0.0
    if len(missing) and longest > config.max_gap_s + 1e-9:
        g = int(gap_at[int(np.argmax(missing))])
        row = np.where(measured)[0][g]
        raise InputError(
            f"gap of {int(missing.max())} missing samples ({longest:.3f} s) after {what} {labels[row]} "
            f"(t={t0 + (s_meas[g] - base) * period:.4f} s) is longer than the maximum {config.max_gap_s:g} s",
            file=file, field=field)
    flags = np.ones(m_samples, dtype=np.uint8)
    flags[s_meas - base] = 0
    t_out = t0 + np.arange(m_samples) * period
    gap_list = tuple(
        (float(t0 + (s_meas[g] - base + 1) * period), int(k)) for g, k in zip(gap_at[:50], missing[:50])
    )
    report = ClockReport(
        method=method,
        rows=n,
        duplicate_rows=int(np.sum(dup & np.concatenate([[False], same]))),
        repeated_stamps=int(repeated),
        jitter_corrected=int(forced),
        conflicting_counters=conflicting,
        stamps_repaired=repaired,
        samples=m_samples,
        gaps=int(len(missing)),
        samples_interpolated=int(missing.sum()) if len(missing) else 0,
        longest_gap_s=longest,
        rate_hz=float(rate),
        rate_source=rate_source,
        rate_rows_hz=rate_rows,
        nominal_rate_hz=config.nominal_rate_hz,
        fit_residual_rms_s=fit_rms,
        fit_residual_max_s=fit_max,
        fit_outliers=outliers,
        stamp_jitter_s=jitter,
        t0_s=float(t0),
        duration_s=float((m_samples - 1) * period),
        gap_list=gap_list,
    )
    return ClockSolution(t_s=t_out, slot_of_row=slot_rel_all, measured=measured, flags=flags, report=report)


# --------------------------------------------------------------------------------------
# presets
# --------------------------------------------------------------------------------------

_XIO_TIME = "Time (s)"
_XIO_GYR = ("Gyroscope X (deg/s)", "Gyroscope Y (deg/s)", "Gyroscope Z (deg/s)")
_XIO_ACC = ("Accelerometer X (g)", "Accelerometer Y (g)", "Accelerometer Z (g)")
_XIO_MAG = ("Magnetometer X (uT)", "Magnetometer Y (uT)", "Magnetometer Z (uT)")
#: NGIMU default sensor rate (Hz), x-io NGIMU user manual
XIO_NOMINAL_RATE_HZ = 400.0
#: Xsens PacketCounter is a uint16; SampleTimeFine counts 10 kHz ticks in a uint32
XSENS_COUNTER_MODULUS = 65536
XSENS_SAMPLETIMEFINE_S = 1e-4
XSENS_SAMPLETIMEFINE_MODULUS = 2**32

_RATE_RE = re.compile(r"(?i)(?:frequency|rate)\D{0,20}?([0-9]+(?:\.[0-9]+)?)\s*hz")


def preamble_rate_hz(preamble: Sequence[str]) -> float | None:
    """A sample rate stated in a preamble line (``Acquisition frequency: 100 Hz``)."""
    for line in preamble:
        m = _RATE_RE.search(line)
        if m:
            return float(m.group(1))
    return None


def detect_preset(table: Table) -> str:
    """``xsens`` for an MT Manager header, ``xio`` for an x-io Gait-Tracking header, else ``csv``."""
    names = set(table.names or ())
    if {"Acc_X", "Gyr_X"} <= names or "PacketCounter" in names:
        return "xsens"
    if _XIO_TIME in names and set(_XIO_GYR) <= names:
        return "xio"
    return "csv"


def preset_column_map(preset: str, table: Table, *, rate_hz: float | None = None) -> ColumnMap:
    """The column map of a preset for this table (``csv``: inferred from the header)."""
    names = table.names or ()
    if preset == "xio":
        need = (_XIO_TIME,) + _XIO_GYR + _XIO_ACC
        missing = [c for c in need if c not in names]
        if missing:
            raise InputError(f"not an x-io Gait-Tracking CSV: missing columns {missing}", file=table.path,
                             field=f"column {missing[0]!r}")
        mag = _XIO_MAG if set(_XIO_MAG) <= set(names) else None
        return ColumnMap(time=_XIO_TIME, time_unit="s", gyr=_XIO_GYR, gyr_unit="deg/s", acc=_XIO_ACC,
                         acc_unit="g", mag=mag, mag_unit="uT", delimiter=table.delimiter)
    if preset == "xsens":
        need = ("Acc_X", "Acc_Y", "Acc_Z", "Gyr_X", "Gyr_Y", "Gyr_Z")
        missing = [c for c in need if c not in names]
        if missing:
            raise InputError(
                f"not an Xsens MT Manager export with calibrated inertial data: missing columns {missing}",
                file=table.path, field=f"column {missing[0]!r}")
        has_counter = "PacketCounter" in names
        has_fine = "SampleTimeFine" in names
        rate = rate_hz if rate_hz is not None else preamble_rate_hz(table.preamble)
        if not has_fine and not has_counter:
            raise InputError("an Xsens export needs a PacketCounter or SampleTimeFine column", file=table.path,
                             field="column 'PacketCounter'")
        if not has_fine and rate is None:
            raise InputError("sample rate unknown (no SampleTimeFine, no rate in the preamble); give the rate",
                             file=table.path, field="column 'PacketCounter'")
        mag = ("Mag_X", "Mag_Y", "Mag_Z") if {"Mag_X", "Mag_Y", "Mag_Z"} <= set(names) else None
        return ColumnMap(
            counter="PacketCounter" if has_counter else None,
            counter_modulus=XSENS_COUNTER_MODULUS if has_counter else None,
            time="SampleTimeFine" if has_fine else None,
            time_unit=XSENS_SAMPLETIMEFINE_S,
            time_modulus=float(XSENS_SAMPLETIMEFINE_MODULUS) if has_fine else None,
            rate_hz=rate,
            gyr=("Gyr_X", "Gyr_Y", "Gyr_Z"), gyr_unit="rad/s",
            acc=("Acc_X", "Acc_Y", "Acc_Z"), acc_unit="m/s^2",
            mag=mag, mag_unit="normalised",
            delimiter=table.delimiter,
        )
    if preset == "csv":
        return infer_column_map(table, rate_hz=rate_hz)
    raise InputError(f"unknown preset {preset!r} (known: {', '.join(PRESETS)})", file=table.path, field="preset")


_KIND_RE = {
    "time": re.compile(r"(?i)^(time|timestamp|t)(?:[_ ]?s)?$"),
    "gyr": re.compile(r"(?i)^(gyr|gyro|gyroscope|omega|angular[_ ]?rate|angvel|w)$"),
    "acc": re.compile(r"(?i)^(acc|accel|accelerometer|acceleration|a|f)$"),
    "mag": re.compile(r"(?i)^(mag|magn|magnetometer|magnetic[_ ]?field|m)$"),
}
_NAME_RE = re.compile(r"^\s*(?P<base>.*?)[\s_:.]*(?:[\(\[](?P<unit>[^\)\]]*)[\)\]])?\s*$")
_AXIS_RE = re.compile(r"(?i)^(?P<kind>.*?)[\s_.\-]*(?P<axis>[xyz])$")


def infer_column_map(table: Table, *, rate_hz: float | None = None) -> ColumnMap:
    """Infer a column map from header names that carry their unit.

    Recognised: ``time (s)``/``timestamp [ms]``, ``<gyr|gyro|gyroscope>[_ ]<x|y|z> (unit)``,
    the same for ``acc|accel|accelerometer`` and ``mag|magnetometer``, a ``counter`` /
    ``PacketCounter`` / ``sample`` column with ``rate_hz``. A missing unit is an error
    (units are never guessed).
    """
    names = table.names
    if not names:
        raise InputError("the file has no header; give --columns", file=table.path, field="--columns")
    found: dict[str, dict] = {"gyr": {}, "acc": {}, "mag": {}}
    units: dict[str, str | None] = {}
    time_col = counter_col = None
    time_unit = None
    for name in names:
        m = _NAME_RE.match(name)
        base, unit = (m.group("base"), m.group("unit")) if m else (name, None)
        if re.fullmatch(r"(?i)(packet[_ ]?)?counter|sample[_ ]?(number|index|count)?", base.strip()):
            counter_col = name
            continue
        if _KIND_RE["time"].match(base.strip()):
            time_col, time_unit = name, unit
            continue
        am = _AXIS_RE.match(base.strip())
        if not am:
            continue
        for kind in ("gyr", "acc", "mag"):
            if _KIND_RE[kind].match(am.group("kind").strip()):
                found[kind][am.group("axis").lower()] = name
                units.setdefault(kind, unit)
                if units[kind] != unit:
                    raise InputError(f"{kind} axes have different units ({units[kind]!r} vs {unit!r})",
                                     file=table.path, field=f"column {name!r}")
    for kind in ("gyr", "acc"):
        if set(found[kind]) != {"x", "y", "z"}:
            raise InputError(f"cannot infer the {kind} columns from the header; give --columns", file=table.path,
                             field=f"column {kind}_x/y/z")
        if not units.get(kind):
            raise InputError(f"the {kind} columns carry no unit in the header; give --columns", file=table.path,
                             field=f"column {found[kind]['x']!r}")
    if time_col is None and counter_col is None:
        raise InputError("cannot infer a time or counter column from the header; give --columns",
                         file=table.path, field="column time")
    if time_col is not None and not time_unit:
        raise InputError("the time column carries no unit in the header; give --columns", file=table.path,
                         field=f"column {time_col!r}")
    if time_col is None and rate_hz is None:
        rate_hz = preamble_rate_hz(table.preamble)
    mag = tuple(found["mag"][a] for a in "xyz") if set(found["mag"]) == {"x", "y", "z"} else None
    try:
        return ColumnMap(
            time=time_col, time_unit=time_unit or "s", counter=counter_col, rate_hz=rate_hz,
            gyr=tuple(found["gyr"][a] for a in "xyz"), gyr_unit=units["gyr"],
            acc=tuple(found["acc"][a] for a in "xyz"), acc_unit=units["acc"],
            mag=mag, mag_unit=units.get("mag") or "uT", delimiter=table.delimiter,
        )
    except InputError as err:
        raise InputError(err.detail, file=table.path, field=err.field) from None


# --------------------------------------------------------------------------------------
# import
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImportOptions:
    """Options of ``import_imu``.

    clock: the clock reconstruction settings; rate_hz: sample rate of a counter-only file
    (overrides the preamble's); mag_field_uT: field magnitude that a normalised
    magnetometer (Xsens: 1 = the field at calibration) is scaled by (uT). 50 uT is a
    mid-latitude value (World Magnetic Model: ~47 uT in France, ~50 uT in Sweden); the
    magnetometer only gives the initial heading, which does not depend on the scale.
    stream_clock: the clock name the stream records on (``"suit"`` = the session clock).
    """

    clock: ClockConfig = field(default_factory=ClockConfig)
    rate_hz: float | None = None
    mag_field_uT: float = 50.0
    stream_clock: str = "suit"

    def __post_init__(self) -> None:
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise InputError(f"rate must be a positive number of Hz, got {self.rate_hz!r}", field="rate_hz")
        if not (math.isfinite(self.mag_field_uT) and self.mag_field_uT > 0):
            raise InputError(f"mag_field_uT must be > 0, got {self.mag_field_uT!r}", field="mag_field_uT")
        if not self.stream_clock or not self.stream_clock.strip():
            raise InputError("stream clock name is empty", field="stream_clock")


@dataclass(frozen=True)
class ImportReport:
    """What ``import_imu`` read and did.

    ``sample_of_row[i]``: output sample index of the i-th line of the data section (0-based,
    non-empty lines after the header, in file order), -1 for a rejected line (wrong number
    of fields, or no finite clock/gyro/accelerometer values). Event annotations given as row
    indices map onto samples through it."""

    file: str
    preset: str
    segment: str
    name: str
    columns: str
    delimiter: str
    header: bool
    preamble_lines: int
    rows_read: int
    rows_rejected: int
    rejected_lines: tuple[int, ...]
    mag_samples_interpolated: int
    clock: ClockReport
    sample_of_row: np.ndarray
    notes: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        """JSON-serialisable summary (without the per-row mapping)."""
        return {
            "file": self.file, "preset": self.preset, "segment": self.segment, "name": self.name,
            "columns": self.columns, "delimiter": _DELIMITERS.get(self.delimiter, self.delimiter),
            "header": self.header, "preamble_lines": self.preamble_lines, "rows_read": self.rows_read,
            "rows_rejected": self.rows_rejected, "rejected_lines": list(self.rejected_lines[:50]),
            "mag_samples_interpolated": self.mag_samples_interpolated, "clock": self.clock.to_dict(),
            "notes": list(self.notes),
        }

    def summary(self) -> str:
        """A few human-readable lines saying exactly what was done."""
        c = self.clock
        lines = [
            f"{self.file} -> {self.name} ({self.segment}), preset {self.preset}: {self.rows_read} rows, "
            f"{c.samples} samples, {c.duration_s:.3f} s",
            f"  clock: {c.method}; rate {c.rate_hz:.4f} Hz ({c.rate_source})"
            + (f", raw rows/span {c.rate_rows_hz:.4f} Hz" if c.rate_rows_hz else "")
            + (f", nominal {c.nominal_rate_hz:g} Hz" if c.nominal_rate_hz else ""),
            f"  repairs: {c.duplicate_rows} duplicate rows dropped, {c.repeated_stamps} repeated stamps, "
            f"{c.jitter_corrected} jittered stamps re-placed, "
            f"{c.conflicting_counters} conflicting counters, {c.stamps_repaired} stamp glitches, "
            f"{c.gaps} gaps filled ({c.samples_interpolated} samples interpolated, longest {c.longest_gap_s:.4f} s), "
            f"{self.rows_rejected} rows rejected",
        ]
        if c.fit_residual_rms_s is not None:
            lines.append(f"  clock fit residual: rms {c.fit_residual_rms_s * 1e6:.1f} us, "
                         f"max {c.fit_residual_max_s * 1e6:.1f} us, {c.fit_outliers} outliers"
                         + (f"; stamp jitter +-{c.stamp_jitter_s * 1e6:.1f} us" if c.stamp_jitter_s is not None else ""))
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


@dataclass(frozen=True)
class ImuImport:
    """An imported stream and its report."""

    stream: ImuStream
    report: ImportReport


def import_imu(
    path: str | Path,
    segment: str,
    *,
    name: str | None = None,
    preset: str = "auto",
    columns: ColumnMap | str | None = None,
    options: ImportOptions = ImportOptions(),
) -> ImuImport:
    """Read one IMU export into an ``ImuStream`` (SI units, uniform reconstructed clock).

    ``segment``: a body segment (``models.body.SEGMENTS``) or ``"receiver"``; ``name``
    defaults to the segment. ``preset``: ``auto`` | ``xio`` | ``xsens`` | ``csv``;
    ``columns`` (a ``ColumnMap`` or its text form) overrides the preset's map.
    """
    file = str(path)
    if segment not in IMPORT_SEGMENTS:
        raise InputError(f"unknown segment {segment!r} (known: {', '.join(IMPORT_SEGMENTS)})", file=file,
                         field="segment")
    if preset not in PRESETS:
        raise InputError(f"unknown preset {preset!r} (known: {', '.join(PRESETS)})", file=file, field="preset")
    cmap: ColumnMap | None
    if isinstance(columns, str):
        cmap = ColumnMap.parse(columns, file=file)
    else:
        cmap = columns
    table = read_table(path, delimiter=cmap.delimiter if cmap else None)
    used_preset = detect_preset(table) if preset == "auto" else preset
    if cmap is None:
        cmap = preset_column_map(used_preset, table, rate_hz=options.rate_hz)
    else:
        used_preset = "columns"
        if options.rate_hz is not None:
            cmap = replace(cmap, rate_hz=options.rate_hz)
    if len(table.data) == 0:
        raise InputError("no data rows", file=file)
    notes: list[str] = []

    def cols(refs, what):
        return [table.column(r, what=what) for r in refs]

    gi = cols(cmap.gyr, "gyr")
    ai = cols(cmap.acc, "acc")
    mi = cols(cmap.mag, "mag") if cmap.mag else None
    ti = table.column(cmap.time, what="time") if cmap.time is not None else None
    ci = table.column(cmap.counter, what="counter") if cmap.counter is not None else None

    data = table.data
    clock_cols = [c for c in (ti, ci) if c is not None]
    valid = np.all(np.isfinite(data[:, gi + ai + clock_cols]), axis=1)
    rows_total = len(data)
    if valid.sum() < 2:
        raise InputError(f"fewer than 2 rows with finite {', '.join(_col_names(table, gi + ai + clock_cols))}",
                         file=file)
    rows_invalid = int((~valid).sum())
    d = data[valid]
    line_nos = table.line_numbers[valid]

    time_scale = time_unit_seconds(cmap.time_unit, file=file, field_name="time unit")
    stamps = d[:, ti] * time_scale if ti is not None else None
    counter = d[:, ci] if ci is not None else None
    stamp_mod = cmap.time_modulus * time_scale if cmap.time_modulus is not None else None
    nominal = options.clock.nominal_rate_hz
    if nominal is None:
        if used_preset == "xio":
            nominal = XIO_NOMINAL_RATE_HZ
        elif cmap.rate_hz is not None:
            nominal = cmap.rate_hz
    # the nominal rate is reported, and seeds the period only where it was configured
    clock_cfg = options.clock
    clock_name = _col_names(table, [ti if ti is not None else ci])[0]
    solution = reconstruct_clock(
        stamps_s=stamps, counter=counter, rate_hz=cmap.rate_hz, values=d,
        counter_modulus=cmap.counter_modulus, stamp_modulus_s=stamp_mod, config=clock_cfg,
        file=file, field=f"column {clock_name!r}", row_labels=line_nos,
    )
    rep = replace(solution.report, nominal_rate_hz=nominal)
    solution = replace(solution, report=rep)
    if not (PLAUSIBLE_RATE_HZ[0] <= rep.rate_hz <= PLAUSIBLE_RATE_HZ[1]):
        raise InputError(f"sample rate {rep.rate_hz:.6g} Hz is implausible for an IMU "
                         f"({PLAUSIBLE_RATE_HZ[0]:g}-{PLAUSIBLE_RATE_HZ[1]:g} Hz): check the time unit or rate",
                         file=file, field=f"column {clock_name!r}")

    gyr_S = solution.fill(d[:, gi]) * GYR_UNITS[cmap.gyr_unit]
    acc_S = solution.fill(d[:, ai]) * ACC_UNITS[cmap.acc_unit]
    mag_S = None
    mag_interp = 0
    if mi is not None:
        raw_mag = d[:, mi]
        if not np.isfinite(raw_mag).any():
            notes.append("magnetometer columns are empty; no magnetometer")
        else:
            placed = np.full((len(solution.t_s), 3), np.nan)
            placed[solution.slot_of_row[solution.measured]] = raw_mag[solution.measured]
            mag_interp = int(np.sum(~np.all(np.isfinite(placed), axis=1) & (solution.flags == 0)))
            scale = MAG_UNITS[cmap.mag_unit]
            if scale is None:
                scale = options.mag_field_uT
                notes.append(f"normalised magnetometer scaled by {options.mag_field_uT:g} uT")
            mag_S = solution.fill(raw_mag) * scale
    if rep.nominal_rate_hz and abs(rep.rate_hz / rep.nominal_rate_hz - 1) > 0.002:
        notes.append(f"measured rate {rep.rate_hz:.4f} Hz differs from the nominal {rep.nominal_rate_hz:g} Hz "
                     f"by {100 * (rep.rate_hz / rep.nominal_rate_hz - 1):+.2f} %")
    if rep.fit_residual_max_s is not None and rep.fit_residual_max_s > 0.5 / rep.rate_hz:
        notes.append(f"stamps deviate from a uniform clock by up to {rep.fit_residual_max_s * 1e3:.2f} ms "
                     "(more than half a sample): the device clock drifts")

    # index over every line of the data section (parsed or rejected), in file order
    all_lines = np.union1d(table.line_numbers, np.asarray(table.rejected_lines, dtype=np.int64))
    sample_of_row = np.full(len(all_lines), -1, dtype=np.int64)
    sample_of_row[np.searchsorted(all_lines, line_nos)] = solution.slot_of_row
    flags = solution.flags.copy()
    stream = ImuStream(
        name=name or segment,
        segment=segment,
        t_s=solution.t_s,
        acc_S=acc_S,
        gyr_S=gyr_S,
        mag_S=mag_S,
        clock=options.stream_clock,
        flags=flags,
    )
    report = ImportReport(
        file=file,
        preset=used_preset,
        segment=segment,
        name=stream.name,
        columns=cmap.to_text(),
        delimiter=table.delimiter,
        header=table.names is not None,
        preamble_lines=len(table.preamble),
        rows_read=rows_total + len(table.rejected_lines),
        rows_rejected=rows_invalid + len(table.rejected_lines),
        rejected_lines=tuple(sorted(table.rejected_lines + tuple(int(x) for x in table.line_numbers[~valid]))),
        mag_samples_interpolated=mag_interp,
        clock=rep,
        sample_of_row=sample_of_row,
        notes=tuple(notes),
    )
    return ImuImport(stream=stream, report=report)


def _col_names(table: Table, idx: list[int]) -> list[str]:
    return [table.names[i] if table.names else str(i) for i in idx]


# --------------------------------------------------------------------------------------
# annotated gait trials (Voisard et al. 2023, IPOL): three Xsens files + a JSON of events
# --------------------------------------------------------------------------------------

#: file suffix -> segment of the Voisard et al. (2023) data set: lower back (L5), left/right foot
VOISARD_FILES: dict[str, str] = {"lb": "pelvis", "lf": "foot_l", "rf": "foot_r"}
#: stature used when a trial's JSON has none (``"Height": NaN``), m: a mid-range adult value;
#: it only sets the nominal segment lengths (and the pelvis-to-foot leg-length bound)
VOISARD_DEFAULT_HEIGHT_M = 1.70


@dataclass(frozen=True)
class GaitTrial:
    """One annotated trial as a session (session clock, s) with its events.

    swings_s: {foot segment: (M, 2) [toe-off, heel-strike] times}, one row per annotated swing
    (the JSON's ``LeftFootEvents`` / ``RightFootEvents`` pairs); stance runs from a pair's heel
    strike to the next pair's toe-off. trial_s / uturn_s: ``TrialBoundaries`` and
    ``UTurnBoundaries`` as times. The JSON's row indices are mapped onto samples through each
    file's ``ImportReport.sample_of_row`` (packets lost over the radio shift them otherwise).
    """

    name: str
    session: Session
    reports: dict[str, ImportReport]
    swings_s: dict[str, np.ndarray]
    trial_s: tuple[float, float]
    uturn_s: tuple[float, float]
    height_source: str
    meta: dict


def read_voisard_trial(folder: str | Path, trial: str, *, height_m: float | None = None) -> GaitTrial:
    """Import ``{trial}_lb.txt``, ``_lf.txt``, ``_rf.txt`` and ``{trial}.json`` from ``folder``.

    ``height_m`` overrides the JSON's ``Height`` (cm); without either, ``VOISARD_DEFAULT_HEIGHT_M``.
    """
    import json

    from gnssmocap.io.session import Subject

    folder = Path(folder)
    jpath = folder / f"{trial}.json"
    try:
        meta = json.loads(jpath.read_text())
    except FileNotFoundError:
        raise InputError("no such file", file=str(jpath)) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"not valid JSON: {err}", file=str(jpath)) from None
    imports = {seg: import_imu(folder / f"{trial}_{suffix}.txt", seg) for suffix, seg in VOISARD_FILES.items()}

    def times(seg: str, rows, fld: str) -> np.ndarray:
        rows = np.asarray(rows, dtype=np.int64)
        sor = imports[seg].report.sample_of_row
        if rows.size and (rows.min() < 0 or rows.max() >= len(sor)):
            raise InputError(f"row index outside the file's {len(sor)} data rows", file=str(jpath), field=fld)
        samples = sor[rows]
        if np.any(samples < 0):
            raise InputError("an event falls on a rejected row", file=str(jpath), field=fld)
        return np.asarray(imports[seg].stream.t_s, float)[samples]

    try:
        swings = {}
        for seg, key in (("foot_l", "LeftFootEvents"), ("foot_r", "RightFootEvents")):
            ev = np.asarray(meta[key], dtype=np.int64).reshape(-1, 2)
            if np.any(ev[:, 1] < ev[:, 0]) or np.any(ev[1:, 0] < ev[:-1, 1]):
                raise InputError("pairs must be [toe-off, heel-strike], in time order", file=str(jpath), field=key)
            swings[seg] = times(seg, ev.ravel(), key).reshape(-1, 2)
        trial_s = tuple(times("pelvis", meta["TrialBoundaries"], "TrialBoundaries").tolist())
        uturn_s = tuple(times("pelvis", meta["UTurnBoundaries"], "UTurnBoundaries").tolist())
    except KeyError as err:
        raise InputError("missing key", file=str(jpath), field=str(err.args[0])) from None
    except (TypeError, ValueError):
        raise InputError("events must be pairs of integer row indices", file=str(jpath)) from None
    if height_m is None:
        h = meta.get("Height")
        if isinstance(h, (int, float)) and math.isfinite(h) and 50 <= h <= 250:
            height_m, source = float(h) / 100.0, "json"
        else:
            height_m, source = VOISARD_DEFAULT_HEIGHT_M, "default"
    else:
        source = "given"
    session = Session(
        imus={seg: imp.stream for seg, imp in imports.items()},
        subject=Subject(height_m=float(height_m)),
        metadata={"imu_import": [imp.report.to_dict() for imp in imports.values()], "voisard2023": meta},
    )
    return GaitTrial(trial, session, {s: i.report for s, i in imports.items()}, swings, trial_s, uturn_s, source, meta)
