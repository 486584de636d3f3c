"""Extended Kalman filter with the constant velocity and turn rate (CVTR) model.

State `x = [x, y, yaw, v, omega]` (m, m, rad, m/s, rad/s): position on the
floor, heading (the direction of motion; for a person also the torso's
facing), speed along the heading and turn rate. Pure numpy; time steps are
arguments. Arrays may carry leading batch axes: `x (..., 5)`, `P (..., 5, 5)`.
The tracker's per-step numerics run these motion and measurement models compiled
(`tracking_kernel.py`); their numpy specification (`cvtr_step_and_jacobian`, `process_noise`,
`damped_step`, the EKF predict and update) is tests/reference/tracking_kernel_spec.py.

Motion model over a step `T` (exact integration of the CVTR ODE):

    yaw' = yaw + omega T
    x'   = x + v A,   A = (sin(yaw + omega T) - sin yaw) / omega
    y'   = y + v B,   B = (cos yaw - cos(yaw + omega T)) / omega
    v'   = v,  omega' = omega

with the omega -> 0 limit taken by the Taylor series of A and B (no division
by a vanishing omega):

    A = T cos yaw - (omega T^2 / 2) sin yaw - (omega^2 T^3 / 6) cos yaw + O(omega^3)
    B = T sin yaw + (omega T^2 / 2) cos yaw - (omega^2 T^3 / 6) sin yaw + O(omega^3)

Damped variant (a person coming to a stop; `ProcessNoise.speed_tau_s` = tau
finite): speed and turn rate decay together, v(t) = v e^{-t/tau},
omega(t) = omega e^{-t/tau}. The curvature omega/v stays constant, so the path
is the same arc as the CVTR one, run for the arc length v T_e instead of v T:

    T_e = tau (1 - e^{-T/tau})          (-> T as tau -> inf)
    [x', y', yaw'] = CVTR step over T_e,  v' = v e^{-T/tau},  omega' = omega e^{-T/tau}
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.geometry import wrap_angle

STATE_DIM = 5
IX, IY, IYAW, IV, IW = 0, 1, 2, 3, 4
# |omega T| below this uses the series form of A, B (error ~ (omega T)^3 T).
_SMALL_TURN = 1e-3


@dataclass(frozen=True)
class ProcessNoise:
    """Continuous white-noise intensities of the CVTR model.

    accel_sigma: sqrt of the spectral density of the longitudinal
    acceleration (m/s^2/sqrt(Hz)); yaw_accel_sigma likewise for omega';
    lateral_sigma: lateral position random walk (m/sqrt(s)).
    """

    accel_sigma: float
    yaw_accel_sigma: float
    lateral_sigma: float
    # speed / turn-rate decay time constant (s) of the damped (stopping) model; inf = plain CVTR
    speed_tau_s: float = float("inf")
    # (fields may also be arrays broadcasting to a batch's leading axes: one model per row)


_FLIP = np.diag([1.0, 1.0, 1.0, -1.0, 1.0])


def flip_heading(x: np.ndarray, P: np.ndarray):
    """Apply the motion-preserving flip (yaw + pi, -v); covariance by its Jacobian."""
    x1 = x.copy()
    x1[IYAW] = float(wrap_angle(x[IYAW] + np.pi))
    x1[IV] = -x[IV]
    return x1, _FLIP @ P @ _FLIP
