"""The decision-vector and parameter-vector layouts: the one place that knows where
every variable lives (STYLE: nobody writes ``w[17:21]``).

Decision vector, ordered by time so that the KKT matrix is banded for the sparse solver:
for each instant k = 0..n_inst-1 and each sensor s (in ``sensors`` order) the block
``p (3) m, v (3) m/s, q (4), bw (3) rad/s`` (position, velocity, orientation q_LS and
gyroscope bias of the sensor, in L), then at the end one constant accelerometer bias
``ba (3) m/s^2`` per sensor (eq. 2.21).

Extra (non-sensor) states: ``instant_extras`` are appended at the end of each instant's block
(after every sensor's p, v, q, bw) in the order given, e.g. ``("gnss_err", 3)``, the GNSS
position-error state (m, L); ``constant_extras`` are appended after the accelerometer biases,
in the order given, e.g. ``body`` (segment lengths, m, ``gnssmocap.estimator.calibration``) and
``mount.<sensor>`` (3, rotation-vector correction of a sensor-to-segment mount, rad). Empty (the
default), the layout is the one above, index for index.
"""

from __future__ import annotations

import numpy as np

STATE_FIELDS: tuple[tuple[str, int], ...] = (("p", 3), ("v", 3), ("q", 4), ("bw", 3))
STATE_DIM = sum(d for _, d in STATE_FIELDS)


class Layout:
    """Where each variable is in the decision vector ``x``.

    ``idx(sensor, field)`` gives an ``(n_inst, dim)`` index array (``field`` in p, v, q, bw),
    ``idx(sensor, field, k)`` the ``(dim,)`` indices at instant k, ``idx(sensor, "ba")`` the
    ``(3,)`` accelerometer-bias indices. ``slice("sensor.pelvis.q", k)`` is the same as a slice.
    """

    def __init__(self, sensors: tuple[str, ...], n_inst: int, instant_extras: tuple = (), constant_extras: tuple = ()):
        if n_inst < 1:
            raise ValueError("a problem needs at least one instant")
        self.sensors = tuple(sensors)
        self.n_inst = int(n_inst)
        self.instant_extras = tuple((str(n), int(d)) for n, d in instant_extras)
        self.constant_extras = tuple((str(n), int(d)) for n, d in constant_extras)
        names = [n for n, _ in self.instant_extras + self.constant_extras]
        if len(set(names)) != len(names):
            raise ValueError(f"extra state names repeat: {names}")
        self.sensor_step = STATE_DIM * len(self.sensors)
        self.extra_step = sum(d for _, d in self.instant_extras)
        self.per_step = self.sensor_step + self.extra_step
        self._field_off: dict[tuple[str, str], int] = {}
        off = 0
        for s in self.sensors:
            for name, dim in STATE_FIELDS:
                self._field_off[(s, name)] = off
                off += dim
        self._extra_off: dict[str, tuple[int, int, bool]] = {}  # name -> (offset, dim, per instant)
        for name, dim in self.instant_extras:
            self._extra_off[name] = (off, dim, True)
            off += dim
        self.ba_off = self.n_inst * self.per_step
        off = self.ba_off + 3 * len(self.sensors)
        for name, dim in self.constant_extras:
            self._extra_off[name] = (off, dim, False)
            off += dim
        self.n_x = off
        self._dims = dict(STATE_FIELDS)

    def has_extra(self, name: str) -> bool:
        return name in self._extra_off

    def idx_extra(self, name: str, k: int | None = None) -> np.ndarray:
        """Indices of an extra state: ``(n_inst, dim)`` for a per-instant one (``(dim,)`` at
        instant k), ``(dim,)`` for a constant one."""
        if name not in self._extra_off:
            raise KeyError(f"no extra state {name!r} in the layout")
        off, dim, per_inst = self._extra_off[name]
        base = off + np.arange(dim)
        if not per_inst:
            return base
        if k is None:
            return np.arange(self.n_inst)[:, None] * self.per_step + base[None, :]
        if not 0 <= k < self.n_inst:
            raise IndexError(f"instant {k} outside 0..{self.n_inst - 1}")
        return k * self.per_step + base

    def idx(self, sensor: str, field: str, k: int | None = None) -> np.ndarray:
        if sensor not in self.sensors:
            raise KeyError(f"no sensor {sensor!r} in the layout ({', '.join(self.sensors)})")
        if field == "ba":
            i = self.sensors.index(sensor)
            return self.ba_off + 3 * i + np.arange(3)
        dim = self._dims[field]
        base = self._field_off[(sensor, field)] + np.arange(dim)
        if k is None:  # built once per (sensor, field), read-only (the filter asks ~100 times a step)
            cache = self.__dict__.setdefault("_idx_all", {})
            ii = cache.get((sensor, field))
            if ii is None:
                ii = np.arange(self.n_inst)[:, None] * self.per_step + base[None, :]
                ii.flags.writeable = False
                cache[(sensor, field)] = ii
            return ii
        if not 0 <= k < self.n_inst:
            raise IndexError(f"instant {k} outside 0..{self.n_inst - 1}")
        return k * self.per_step + base

    def slice(self, name: str, k: int | None = None) -> slice:
        """``slice("sensor.pelvis.q", k)`` or ``slice("sensor.pelvis.ba")``."""
        kind, sensor, field = name.split(".")
        if kind != "sensor":
            raise KeyError(name)
        ii = self.idx(sensor, field, k)
        return slice(int(ii[0]), int(ii[-1]) + 1)

    def step_idx(self, k: int) -> np.ndarray:
        """All state indices of instant k."""
        return k * self.per_step + np.arange(self.per_step)

    def unpack(self, x: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
        """``{sensor: {"p": (n,3), "v": (n,3), "q": (n,4), "bw": (n,3), "ba": (3,)}}``, and
        ``"extras": {name: (n, dim) or (dim,)}`` when the layout has extra states."""
        x = np.asarray(x, dtype=float).ravel()
        out: dict = {}
        for s in self.sensors:
            d = {f: x[self.idx(s, f)] for f, _ in STATE_FIELDS}
            d["ba"] = x[self.idx(s, "ba")]
            out[s] = d
        if self._extra_off:
            out["extras"] = {n: x[self.idx_extra(n)] for n in self._extra_off}
        return out

    def pack(self, states: dict) -> np.ndarray:
        """Inverse of ``unpack``; extra states missing from ``states["extras"]`` are zero."""
        x = np.zeros(self.n_x)
        for s in self.sensors:
            for f, _ in STATE_FIELDS:
                x[self.idx(s, f)] = states[s][f]
            x[self.idx(s, "ba")] = states[s]["ba"]
        for n, v in states.get("extras", {}).items():
            if n in self._extra_off:
                x[self.idx_extra(n)] = v
        return x


class ParamLayout:
    """Named blocks of the NLP parameter vector, each ``(n_inst, width)``.

    The values live in ``self.values``; ``set(name, array)`` writes a block (broadcasting a
    ``(width,)`` row over instances), ``block(name)`` gives its index array.
    """

    def __init__(self) -> None:
        self._blocks: dict[str, np.ndarray] = {}
        self.n_p = 0
        self.values = np.zeros(0)

    def add(self, name: str, n_inst: int, width: int) -> np.ndarray:
        if name in self._blocks:
            raise KeyError(f"parameter block {name!r} exists")
        idx = self.n_p + np.arange(n_inst * width).reshape(n_inst, width)
        self._blocks[name] = idx
        self.n_p += n_inst * width
        self.values = np.concatenate([self.values, np.zeros(n_inst * width)])
        return idx

    def block(self, name: str) -> np.ndarray:
        return self._blocks[name]

    def set(self, name: str, value: np.ndarray) -> None:
        idx = self._blocks[name]
        v = np.asarray(value, dtype=float)
        v = np.broadcast_to(v.reshape(v.shape[0], -1) if v.ndim > 1 else v, idx.shape)
        self.values[idx] = v

    def names(self) -> list[str]:
        return list(self._blocks)
