"""`schemas.geometry.wrap_angle`: the one wrap to (-pi, pi], in numpy and compiled."""

from __future__ import annotations

import math

import numpy as np

from central_layer import ekf, fusion_kernel, tracking_kernel
from schemas import geometry
from schemas.geometry import wrap_angle


def _angles() -> np.ndarray:
    """Random angles within and far beyond one turn, and the edges of the range."""
    rng = np.random.default_rng(3)
    edges = [math.pi, -math.pi, np.nextafter(math.pi, 0.0), np.nextafter(-math.pi, 0.0),
             np.nextafter(math.pi, 4.0), np.nextafter(-math.pi, -4.0), 0.0, -0.0, 2 * math.pi, -2 * math.pi,
             3 * math.pi, -3 * math.pi, 1e-300, -1e-300, 1e6, -1e6]
    return np.concatenate([edges, rng.normal(0.0, 1.5, 3000), rng.uniform(-40.0, 40.0, 3000)])


def _kernel_before(a: float) -> float:
    """The tracking kernel's own wrap before the redesign (9c11db7), to show the kernels kept their bits."""
    if -math.pi < a <= math.pi:
        return a
    w = (a + math.pi) % (2.0 * math.pi) - math.pi
    if w <= -math.pi:
        w += 2.0 * math.pi
    return w


def test_wrap_angle_range_and_congruence():
    a = _angles()
    w = wrap_angle(a)
    assert w.shape == a.shape and np.all(w > -math.pi) and np.all(w <= math.pi)
    turns = (a - w) / (2.0 * math.pi)
    assert np.allclose(turns, np.round(turns), rtol=0.0, atol=1e-9)
    inside = (a > -math.pi) & (a <= math.pi)
    assert np.array_equal(w[inside], a[inside])  # an angle in range comes back as it is
    assert wrap_angle(-math.pi) == math.pi and wrap_angle(3 * math.pi) == math.pi


def test_wrap_angle_float_and_array_branches_agree_bit_for_bit():
    a = _angles()
    scalar = np.array([wrap_angle(float(v)) for v in a])
    assert np.array_equal(scalar, wrap_angle(a))
    assert np.array_equal(np.array([wrap_angle(v) for v in a]), scalar)  # np.float64 takes the float branch
    assert isinstance(wrap_angle(4.0), float) and np.ndim(wrap_angle(4)) == 0
    assert np.isnan(wrap_angle(float("nan"))) and np.isnan(wrap_angle(np.array([np.nan]))).all()


def test_kernels_compile_the_same_function_and_keep_their_bits():
    assert tracking_kernel.wrap_angle.py_func is geometry.wrap_angle  # compiled, not copied
    assert fusion_kernel.wrap_angle is tracking_kernel.wrap_angle and ekf.wrap_angle is geometry.wrap_angle
    a = _angles()
    compiled = np.array([tracking_kernel.wrap_angle(float(v)) for v in a])
    assert np.array_equal(compiled, wrap_angle(a))
    assert np.array_equal(compiled, np.array([_kernel_before(float(v)) for v in a]))
