"""gnssmocap: GNSS-aided inertial lower-body motion capture.

The import package's source root is ``src/``: ``src/models`` is ``gnssmocap.models``
(pure CasADi builders), ``src/estimator`` is ``gnssmocap.estimator`` (NLP assembly and
solvers), ``src/io`` is ``gnssmocap.io`` (HDF5 sessions and results, importers, devices)
and ``src/sim`` is ``gnssmocap.sim`` (the ground-truth simulator).
"""

import os as _os

# The problems are small dense blocks and large sparse systems: BLAS/OpenMP threads only
# contend on a 2-core machine (a 105x105 eigh took 56 ms with threads, 0.7 ms without).
# Set before numpy/casadi load their libraries when gnssmocap is imported first (the CLI);
# ``gnssmocap.estimator`` also limits the pools at run time (threadpoolctl).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"


def code_fingerprint() -> str:
    """16 hex digits of SHA-256 over the package's own source (``*.py``, ``*.c``, ``*.h``,
    relative paths and contents): which code computed a result, finer than ``__version__``
    (stored in result files; an ablation study reuses only results of the same code)."""
    global _FINGERPRINT
    if _FINGERPRINT is None:
        import hashlib
        from pathlib import Path

        root = Path(__file__).resolve().parent
        h = hashlib.sha256()
        for f in sorted(p for p in root.rglob("*") if p.suffix in (".py", ".c", ".h") and "__pycache__" not in p.parts):
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
        _FINGERPRINT = h.hexdigest()[:16]
    return _FINGERPRINT


_FINGERPRINT: str | None = None
