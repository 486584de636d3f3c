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


def _geometry_before(a: np.ndarray) -> np.ndarray:
    """`schemas.geometry.wrap_angle` before the redesign (9c11db7): the planner's and the simulated
    people's wrap, whose bits the planning figures depend on."""
    return np.pi - (np.pi - np.asarray(a, dtype=float)) % (2 * np.pi)


def _kernel_before(a: float) -> float:
    """The tracking kernel's own wrap before the redesign (9c11db7)."""
    if -math.pi < a <= math.pi:
        return a
    w = (a + math.pi) % (2.0 * math.pi) - math.pi
    if w <= -math.pi:
        w += 2.0 * math.pi
    return w


def _turn_off(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """|x - y| on the circle: a wrap at the +-pi seam counts as no difference."""
    d = np.abs(x - y)
    return np.minimum(d, np.abs(d - 2.0 * math.pi))


def test_wrap_angle_range_and_congruence():
    a = _angles()
    w = wrap_angle(a)
    assert w.shape == a.shape and np.all(w > -math.pi) and np.all(w <= math.pi)
    turns = (a - w) / (2.0 * math.pi)
    assert np.allclose(turns, np.round(turns), rtol=0.0, atol=1e-9)
    inside = (a > -math.pi) & (a <= math.pi)
    assert _turn_off(w[inside], a[inside]).max() <= np.spacing(math.pi)  # in range: back up to one rounding
    assert wrap_angle(-math.pi) == math.pi and wrap_angle(3 * math.pi) == math.pi


def test_wrap_angle_keeps_the_planners_bits():
    """Bit for bit the wrap the planner and the simulated people used, but for the rounding case
    that gave -pi (now pi, as the range says)."""
    a = _angles()
    old = _geometry_before(a)
    fixed = old <= -math.pi
    assert fixed.sum() <= 2
    assert np.array_equal(wrap_angle(a)[~fixed], old[~fixed]) and np.all(wrap_angle(a)[fixed] == math.pi)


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
    # the kernels' own wrap returned an angle in range as it was: now within one rounding of it
    before = np.array([_kernel_before(float(v)) for v in a])
    tol = 2.0 * np.spacing(np.maximum(np.abs(a), 2.0 * math.pi))  # the rounding of a +- pi
    assert np.all(_turn_off(compiled, before) <= tol)


def test_a_kernel_that_compiles_it_in_wraps_bit_for_bit():
    """`fusion_kernel.cluster_yaws` wraps in place with the compiled function inside its own code
    (a stale numba cache of a kernel would keep an older wrap: this fails then)."""
    a = _angles()
    out = a.copy()
    fusion_kernel.cluster_yaws(out, np.ones(a.size), 1.0, np.empty(a.size), np.empty(a.size, bool))
    assert np.array_equal(out, wrap_angle(a))
