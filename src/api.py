"""The Python API that the command line is a thin layer over.

    from gnssmocap import api
    session = api.load_session("walk.h5")
    cfg = api.EstimatorConfig().with_terms(gnss_position=False, gnss_velocity=False)
    est = api.estimate(session, cfg)
    api.save_result(est, "walk-contacts-only.h5")
    print(api.evaluate("walk-contacts-only.h5", truth=session))

Everything takes and returns numpy arrays and dataclasses; CasADi stays inside the estimator.
"""

from __future__ import annotations

import os

from gnssmocap.estimator.config import Calibrate, EstimatorConfig, Robust, SolverOptions, Terms
from gnssmocap.estimator.estimate import Estimate
from gnssmocap.io.session import Session

__all__ = [
    "EstimatorConfig",
    "SolverOptions",
    "Robust",
    "Terms",
    "Calibrate",
    "Estimate",
    "Session",
    "load_session",
    "save_session",
    "simulate",
    "estimate",
    "save_result",
    "load_result",
    "evaluate",
    "export_result",
    "animate_result",
]


def load_session(path: str | os.PathLike, truth: bool = True) -> Session:
    """Read and validate an HDF5 session (docs/session-format.md); ``truth=False`` leaves its
    ground truth unread (``session.truth`` None: what an estimate needs)."""
    from gnssmocap.io.session_h5 import read_session

    return read_session(path, truth=truth)


def save_session(session: Session, path: str | os.PathLike, overwrite: bool = False) -> None:
    from gnssmocap.io.session_h5 import write_session

    write_session(session, path, overwrite=overwrite)


def simulate(**kwargs) -> Session:
    """``simulate(scenario="walking", seed=1, ...)``: a simulated session with ground truth
    (keyword arguments are the fields of ``gnssmocap.sim.SimConfig``). The subject is a
    realistic one by default (its own segment lengths, an imperfect N-pose, no true mounts);
    ``ideal_subject=True`` gives the subject the estimator assumes (docs/calibration.md)."""
    from gnssmocap.sim import SimConfig
    from gnssmocap.sim import simulate as _simulate

    return _simulate(SimConfig(**kwargs))


def estimate(session: Session, cfg: EstimatorConfig | None = None, progress: bool = False, codegen=None) -> Estimate:
    """Estimate with the smoother or the filter (``cfg.solver``).

    ``codegen=True`` (or a ``gnssmocap.estimator.codegen.CodegenOptions``) evaluates the
    stage functions from generated, compiled C (built once, cached); same result."""
    from gnssmocap.estimator.estimate import estimate as _estimate

    return _estimate(session, cfg or EstimatorConfig(), progress=progress, codegen=codegen)


def save_result(est: Estimate, path: str | os.PathLike, overwrite: bool = False) -> None:
    """Write a result file atomically (docs/results-format.md)."""
    from gnssmocap.io.results_h5 import write_result

    write_result(est, path, overwrite=overwrite)


def load_result(path: str | os.PathLike):
    from gnssmocap.io.results_h5 import read_result

    return read_result(path)


def evaluate(result, truth: Session | str | os.PathLike | None = None) -> dict:
    """The metrics of docs/metrics.md for a result (path or loaded) against a session with truth."""
    from gnssmocap.estimator.metrics import compute_metrics
    from gnssmocap.io.results_h5 import read_result

    if isinstance(result, (str, os.PathLike)):
        result = read_result(result)
    elif isinstance(result, Estimate):
        raise TypeError("evaluate() takes a result file or a loaded Result; save the Estimate first")
    if isinstance(truth, (str, os.PathLike)):
        truth = load_session(truth)
    return compute_metrics(result, truth)


def export_result(result, out: str | os.PathLike, fmt: str | None = None, *, force: bool = False,
                  session=None, unit: str | None = None):
    """Write a result (path or loaded) as BVH, C3D, OpenSim .mot or .trc (``fmt`` or the suffix of
    ``out``); refuses a result marked not converged or suspect, and an existing ``out``, unless
    ``force``. See ``gnssmocap.export`` and docs/export.md."""
    from gnssmocap.export import export_result as _export

    return _export(result, out, fmt, force=force, session=session, unit=unit)


def animate_result(result, out: str | os.PathLike, *, session=None, force: bool = False, **kwargs) -> int:
    """Write the 3-D stick-figure animation of a result as .gif or .mp4; keyword arguments are the
    fields of ``gnssmocap.export.animation.AnimationConfig`` (fps, start_s, end_s, ...). Returns
    the number of frames."""
    from gnssmocap.export.animation import AnimationConfig, animate_result as _animate

    return _animate(result, out, AnimationConfig(**kwargs), session=session, force=force)
