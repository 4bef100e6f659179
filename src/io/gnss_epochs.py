"""GNSS epochs: one navigation solution each, the import's options and report, and epochs into
``GnssData`` (ordering, duplicates, the session's arrays)."""

from __future__ import annotations

import datetime as dt
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from gnssmocap.errors import InputError
from gnssmocap.io.session import GnssData
from gnssmocap.models.body import SEGMENTS

if TYPE_CHECKING:
    from gnssmocap.io.gnss_frames import FrameStats


def _frame_stats() -> FrameStats:
    """An empty ``FrameStats``, imported here only: the frame decoders (pyubx2, pynmeagps) stay
    unloaded for the commands that only read these defaults (the CLI's parser)."""
    from gnssmocap.io.gnss_frames import FrameStats

    return FrameStats()


# --- constants --------------------------------------------------------------------------
#: default 1-sigma user-equivalent range error (m) for DOP-derived position sigmas: the
#: GPS SPS performance standard's signal-in-space URE (<= 7.0 m 95 %, about 3.5 m 1-sigma)
#: plus residual ionosphere/troposphere, multipath and receiver noise of a single-frequency
#: receiver under open sky, rounded up
DEFAULT_UERE_M = 4.0
#: default 1-sigma pseudorange-rate error (m/s) for DOP-derived velocity sigmas; u-blox
#: receivers report sAcc of 0.1-0.7 m/s in the logs we have, the thesis' receiver ~0.4 m/s
DEFAULT_VEL_UERE_MPS = 0.2

DROP_REASONS: dict[str, str] = {
    "no_fix": "no fix (GGA quality 0, RMC status V, UBX fixType 0/5)",
    "fix_not_ok": "UBX fix flagged not OK (gnssFixOK 0: outside the receiver's DOP/accuracy masks)",
    "dead_reckoning": "dead reckoning only (quality 6, UBX fixType 1)",
    "manual_or_simulated": "manual input or simulator (quality 7/8)",
    "fix_2d": "2-D fix (height not measured)",
    "no_position": "no position message (only time, DOP, velocity or satellites)",
    "no_height": "position without height (RMC/GLL only, or GGA without altitude)",
    "no_accuracy": "no accuracy at all (no hAcc/vAcc, GST or DOP)",
    "duplicate_time": "a second epoch with the same time",
    "time_not_increasing": "live: epoch time not after the previous epoch's",
}



# --- options, epochs, report ------------------------------------------------------------
@dataclass(frozen=True)
class GnssImportOptions:
    """How a GNSS log becomes ``GnssData``.

    uere_m: 1-sigma user-equivalent range error (m) for DOP-derived position sigmas.
    vel_uere_mps: 1-sigma pseudorange-rate error (m/s) for DOP-derived velocity sigmas.
    antenna_segment / lever_arm_B_m: the antenna's segment and its position in that
        segment's frame B (m); stored with the data for the estimator's lever arm.
    date: UTC date for NMEA logs that never state one (no RMC/ZDA); else None.
    keep_2d: keep 2-D fixes (their height is the receiver's assumption) instead of dropping.
    """

    uere_m: float = DEFAULT_UERE_M
    vel_uere_mps: float = DEFAULT_VEL_UERE_MPS
    antenna_segment: str = "pelvis"
    lever_arm_B_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    date: dt.date | None = None
    keep_2d: bool = False

    def __post_init__(self) -> None:
        for name in ("uere_m", "vel_uere_mps"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise InputError(f"must be a positive number of metres (per s), got {value!r}", field=name)
        if self.antenna_segment not in SEGMENTS:
            raise InputError(
                f"unknown segment {self.antenna_segment!r} (one of {', '.join(SEGMENTS)})",
                field="antenna_segment",
            )
        lever = tuple(float(v) for v in self.lever_arm_B_m)
        if len(lever) != 3 or not all(math.isfinite(v) for v in lever):
            raise InputError("needs three finite numbers (m)", field="lever_arm_B_m")
        if any(abs(v) > 3.0 for v in lever):
            raise InputError("a lever arm beyond 3 m is not on a body", field="lever_arm_B_m")
        object.__setattr__(self, "lever_arm_B_m", lever)
        if self.date is not None and not isinstance(self.date, dt.date):
            raise InputError("must be a datetime.date", field="date")


@dataclass
class GnssEpoch:
    """One navigation solution, assembled from the messages of one receiver epoch.

    t_s: UTC as UNIX seconds (receiver clock). vel_enu_mps: (3,) m/s, NaN where not
    measured. sources: which message gave each quantity (``"position"``, ``"velocity"``,
    ``"sigma_hor"``, ``"sigma_vert"``, ``"sigma_speed"``); a derived σ has source
    ``"derived:<DOP source>"``. host_t_s: host receive time of the epoch's first message.
    """

    t_s: float
    lat_deg: float
    lon_deg: float
    height_m: float
    vel_enu_mps: np.ndarray
    vel_valid: bool
    sigma_hor_m: float
    sigma_vert_m: float
    sigma_speed_mps: float
    fix_quality: int
    fix_dim: int
    sources: dict[str, str]
    host_t_s: float | None = None


@dataclass
class GnssImportReport:
    """What an import met and did; ``lines()`` is what the CLI prints."""

    source: str = "<stream>"
    header_lines: list[str] = field(default_factory=list)
    header_bytes: int = 0
    frames: FrameStats = field(default_factory=_frame_stats)
    epochs_seen: int = 0
    epochs_kept: int = 0
    dropped: Counter = field(default_factory=Counter)
    derived: Counter = field(default_factory=Counter)
    used: Counter = field(default_factory=Counter)
    notes: list[str] = field(default_factory=list)
    orphan_messages: int = 0
    late_messages: int = 0
    #: (t_s or None, reason) of every dropped epoch, in stream order
    dropped_epochs: list[tuple[float | None, str]] = field(default_factory=list)

    def note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)

    def to_dict(self) -> dict[str, Any]:
        f = self.frames
        return {
            "source": self.source,
            "header_lines": len(self.header_lines),
            "header_bytes": self.header_bytes,
            "bytes_total": f.bytes_total,
            "bytes_unparsed": f.bytes_unparsed,
            "messages": dict(sorted(f.frames.items())),
            "bad_checksum": dict(f.bad_checksum),
            "truncated_frames": f.truncated,
            "oversized_frames": f.too_long,
            "undecodable_frames": dict(f.undecodable),
            "first_errors": list(f.first_errors),
            "epochs_seen": self.epochs_seen,
            "epochs_kept": self.epochs_kept,
            "dropped": dict(self.dropped),
            "derived": dict(self.derived),
            "used": dict(sorted(self.used.items())),
            "orphan_messages": self.orphan_messages,
            "late_messages": self.late_messages,
            "notes": list(self.notes),
        }

    def lines(self) -> list[str]:
        f = self.frames
        out = [f"{self.source}: {f.bytes_total} bytes, {sum(f.frames.values())} messages, "
               f"{f.bytes_unparsed} bytes not in any message"]  # fmt: skip
        if self.header_lines:
            out[0] += f" ({self.header_bytes} of them a {len(self.header_lines)}-line # header)"
        if f.frames:
            out.append("  messages: " + ", ".join(f"{k} {v}" for k, v in sorted(f.frames.items())))
        bad = sum(f.bad_checksum.values())
        if bad or f.truncated or f.too_long or f.undecodable:
            parts = [f"bad checksum {dict(f.bad_checksum)}" if bad else "",
                     f"truncated {f.truncated}" if f.truncated else "",
                     f"oversized {f.too_long}" if f.too_long else "",
                     f"undecodable {dict(f.undecodable)}" if f.undecodable else ""]  # fmt: skip
            out.append("  skipped frames: " + ", ".join(p for p in parts if p))
        out.append(f"  epochs: {self.epochs_kept} kept of {self.epochs_seen}")
        for reason, n in sorted(self.dropped.items()):
            out.append(f"  dropped {n}: {DROP_REASONS.get(reason, reason)}")
        if self.used:
            out.append("  sources: " + ", ".join(f"{k} {v}" for k, v in sorted(self.used.items())))
        if self.derived:
            out.append("  derived: " + ", ".join(f"{k} {v}" for k, v in sorted(self.derived.items())))
        if self.orphan_messages or self.late_messages:
            out.append(f"  messages outside any epoch: {self.orphan_messages}, late: {self.late_messages}")
        out.extend(f"  note: {n}" for n in self.notes)
        return out



@dataclass
class _Acc:
    """The messages of one epoch, as decoded values by source."""

    key: Any
    tod_ms: int | None = None  # UTC time of day
    t_s: float | None = None  # absolute UTC (UBX)
    date: dt.date | None = None  # from RMC/ZDA of this epoch
    itow_ms: int | None = None
    host_t_s: float | None = None
    pos: dict[str, tuple[float, float, float | None]] = field(default_factory=dict)
    quality: dict[str, int] = field(default_factory=dict)
    dim: dict[str, int] = field(default_factory=dict)
    vel: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    courseless: set[str] = field(default_factory=set)
    sig_h: dict[str, float] = field(default_factory=dict)
    sig_v: dict[str, float] = field(default_factory=dict)
    sig_s: dict[str, float] = field(default_factory=dict)
    dop: dict[str, dict[str, float]] = field(default_factory=dict)  # source -> {h, v, p}
    status: dict[str, tuple[int, int, int]] = field(default_factory=dict)  # gpsFix, ok, diff
    messages: Counter = field(default_factory=Counter)
    src: str = ""  # the position source chosen when the epoch is closed
    reason: str | None = None  # why it is dropped, or None
    fix_not_ok: bool = False  # UBX: a 2-D/3-D fix with gnssFixOK = 0



# --- to GnssData ----------------------------------------------------------------------------
def order_epochs(epochs: list[GnssEpoch], report: GnssImportReport | None = None) -> list[GnssEpoch]:
    """Epochs in strictly increasing time: sorted (stable), later duplicates dropped.

    A log whose times jump back (two captures concatenated, a receiver reset) is sorted,
    and the report says so; ``GnssData.t_s`` must increase strictly.
    """
    ordered = sorted(epochs, key=lambda e: e.t_s)
    moved = sum(1 for a, b in zip(epochs, ordered) if a is not b)
    out: list[GnssEpoch] = []
    for e in ordered:
        if out and not e.t_s > out[-1].t_s + 1e-6:
            if report is not None:
                report.dropped["duplicate_time"] += 1
                report.dropped_epochs.append((e.t_s, "duplicate_time"))
                report.epochs_kept -= 1
            continue
        out.append(e)
    if moved and report is not None:
        report.note("epoch times are not in order in the log (time jumps back): sorted")
    return out


def epochs_to_gnss_data(epochs: list[GnssEpoch], options: GnssImportOptions | None = None,
                        *, live: bool = False) -> GnssData:  # fmt: skip
    """Stack epochs (time-ordered, as the decoder emits them) into ``GnssData``."""
    options = options or GnssImportOptions()
    m = len(epochs)
    derived = any(v.startswith("derived") for e in epochs for v in e.sources.values()
                  if v)  # fmt: skip
    vel = np.array([e.vel_enu_mps for e in epochs], dtype=float).reshape(m, 3)
    host = None
    if live:
        host = np.array([np.nan if e.host_t_s is None else e.host_t_s for e in epochs], dtype=float)
    return GnssData(
        t_s=np.array([e.t_s for e in epochs], dtype=np.float64),
        lat_deg=np.array([e.lat_deg for e in epochs], dtype=np.float64),
        lon_deg=np.array([e.lon_deg for e in epochs], dtype=np.float64),
        height_m=np.array([e.height_m for e in epochs], dtype=np.float64),
        vel_enu_mps=vel,
        sigma_hor_m=np.array([e.sigma_hor_m for e in epochs], dtype=float),
        sigma_vert_m=np.array([e.sigma_vert_m for e in epochs], dtype=float),
        sigma_speed_mps=np.array([e.sigma_speed_mps for e in epochs], dtype=float),
        fix_quality=np.array([e.fix_quality for e in epochs], dtype=np.int8),
        antenna_segment=options.antenna_segment,
        lever_arm_B_m=np.array(options.lever_arm_B_m, dtype=float),
        clock="receiver",
        sigma_source="derived" if derived else "receiver",
        vel_valid=np.array([e.vel_valid for e in epochs], dtype=bool),
        host_t_s=host,
    )
