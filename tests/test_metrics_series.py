"""The per-instant pelvis error series of ``metrics`` (the one the RMSE metrics and the filter
benchmarks use): truth interpolated in position, nearest in heading, heading wrapped."""

from types import SimpleNamespace

import numpy as np

from gnssmocap.estimator.metrics import pelvis_error_series
from gnssmocap.models.rotations import matrix_to_quat, rot_z


def _truth(t, p, yaw):
    seg = SimpleNamespace(p_L=p, q_L=matrix_to_quat(rot_z(yaw)))
    return SimpleNamespace(t_s=t, segments={"pelvis": seg})


def test_offsets_and_wrapped_heading_are_recovered():
    t_true = np.linspace(0.0, 10.0, 1001)
    p_true = np.column_stack([t_true, 0.5 * t_true, np.zeros_like(t_true)])
    yaw_true = np.full_like(t_true, np.radians(179.0))
    tr = _truth(t_true, p_true, yaw_true)
    t = np.array([0.05, 2.505, 7.0])  # between truth samples: the position is interpolated
    p = np.column_stack([t + 0.3, 0.5 * t - 0.4, np.full(3, 0.1)])
    q = matrix_to_quat(rot_z(np.full(3, np.radians(-178.0))))  # 3 deg past the wrap
    e, dh = pelvis_error_series(t, p, q, tr)
    np.testing.assert_allclose(e, np.tile([0.3, -0.4, 0.1], (3, 1)), atol=1e-12)
    np.testing.assert_allclose(np.degrees(dh), 3.0, atol=1e-9)
