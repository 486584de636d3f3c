"""The central layer's multi-view MLE asks the edge solver only for the yaw's projected
covariance (`refine_poses(cov_map=yaw_map(...))`): its yaw and yaw variance equal those from
the full Laplace covariance (the previous code path: `torso_yaw(joints, valid, covariance)`)."""

import numpy as np

from bench.timing_fusion import N_PEOPLE, synthetic_frames
from central_layer.fusion import _person_stack, multiview_refine
from central_layer.tracker import fusion_params
from edge_node.pose import mle
from edge_node.pose.yaw import torso_yaw
from schemas.config.tracking import TrackerConfig


def test_multiview_yaw_from_the_projected_covariance_equals_the_full_one():
    params = fusion_params(TrackerConfig(estimate_clock_offsets=False))
    rng = np.random.default_rng(5)
    p0 = np.stack([np.linspace(1.0, 14.0, N_PEOPLE), np.tile([-0.8, 0.8], N_PEOPLE // 2)], -1)
    calls = []

    def solver(*args, cov_map, **kw):  # the real solver; also its full covariance, for the comparison
        calls.append(mle.refine_poses(*args, **kw))
        return mle.refine_poses(*args, cov_map=cov_map, **kw)

    for k in range(6):
        yaw = rng.uniform(-np.pi, np.pi, N_PEOPLE)
        frames = synthetic_frames(0.1 * k, p0 + rng.normal(0, 0.3, p0.shape), yaw, rng)
        joints, _, stature = _person_stack(frames)
        q_of = np.tile(np.arange(N_PEOPLE), len(frames)).astype(np.int64)
        if k % 2:
            q_of[q_of >= 6] = -1  # persons 6-9 not fused
        n = int(q_of.max()) + 1
        mv = multiview_refine(frames, q_of, n, joints, stature, params, solver)
        full = calls[-1]
        y, v = torso_yaw(full.joints, np.ones((n, 17), bool), full.covariance)
        np.testing.assert_array_equal(mv.joints, full.joints)
        # the compiled `fusion_kernel.skeleton_poses` sums F = L x in its own order: equal to rounding
        np.testing.assert_allclose(mv.yaw, y, rtol=0, atol=1e-12)
        np.testing.assert_allclose(mv.yaw_var, v, rtol=1e-10)
        assert np.all(mv.ok)
