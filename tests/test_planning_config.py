"""Planning and hallway config sections: defaults of the paper, bad values rejected."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from schemas.config.planning import BaselinesConfig, MPCConfig, PSFieldConfig, RobotConfig
from schemas.config.world import HallwayConfig
from schemas.geometry import HallwayGeometry


def test_paper_defaults():
    r, m, p = RobotConfig(), MPCConfig(), PSFieldConfig()
    assert (r.l_f, r.l_r, r.v_max, r.steer_max) == (1.2, 1.2, 0.7, math.pi / 2)
    assert (m.t_s, m.n_p, m.n_c, m.no_slip_bound) == (0.1, 20, 10, 0.1)
    assert p.s_xx == pytest.approx(2 * p.s_yy)
    assert r.rate_bounds_per_step(0.1) == pytest.approx((0.1, 0.1, math.pi / 240, math.pi / 240))
    per_step = RobotConfig(rate_bounds_unit="per_step")
    assert per_step.rate_bounds_per_step(0.1) == pytest.approx((1, 1, math.pi / 24, math.pi / 24))
    BaselinesConfig()


@pytest.mark.parametrize("cls,kwargs,needle", [
    (RobotConfig, {"v_max": -1}, "v_max"),
    (RobotConfig, {"rate_bounds": (1, 1, 0, 1)}, "rate_bounds"),
    (RobotConfig, {"rate_bounds_unit": "per_minute"}, "rate_bounds_unit"),
    (RobotConfig, {"wheels": 4}, "wheels"),
    (MPCConfig, {"n_c": 30}, "n_c"),
    (MPCConfig, {"no_slip_bound": 0}, "no_slip_bound"),
    (PSFieldConfig, {"s_yy": 0}, "s_yy"),
    (HallwayConfig, {"segments": []}, "segments"),
    (HallwayConfig, {"segments": [{"x_min": 1, "x_max": 0, "y_min": 0, "y_max": 1}]}, "x_max"),
    (HallwayConfig, {"segments": [{"x_min": 0, "x_max": 1, "y_min": 0, "y_max": 1},
                                  {"x_min": 5, "x_max": 6, "y_min": 0, "y_max": 1}]}, "touches no other"),
])
def test_bad_values_fail_naming_the_key(cls, kwargs, needle):
    with pytest.raises(ValidationError, match=needle):
        cls(**kwargs)


def test_default_hallway_is_the_l_with_one_inner_corner():
    g = HallwayGeometry.from_config(HallwayConfig())
    assert g.inside([[1.0, 0.0], [14.0, 9.0]]).all()
    assert not g.inside([[5.0, 3.0]]).any()
    assert g.inner_corners.tolist() == [[12.5, 1.75]]
    # the walls' total length is the L's perimeter
    assert sum(float(((w[1] - w[0]) ** 2).sum() ** 0.5) for w in g.walls) == pytest.approx(2 * 16 + 2 * 11.75)
