"""Random braking-safety checks shared by tests/test_planning_safety.py and tests/test_kernel_specs.py."""

import numpy as np


def safety_instance(rng):
    """A random check: pose (3,), u_prev (4,), u (4,), 6 people (6, 5) and their std (6,)."""
    pose = np.array([rng.uniform(0, 5), rng.uniform(-1, 1), rng.uniform(-3, 3)])
    v = rng.uniform(-0.2, 0.7)
    u_prev = np.array([v, v * rng.uniform(0.9, 1.1), *rng.uniform(-0.5, 0.5, 2)])
    u = u_prev + rng.uniform(-0.1, 0.1, 4)
    h = np.column_stack([pose[0] + rng.uniform(-5, 5, 6), pose[1] + rng.uniform(-4, 4, 6), rng.uniform(-3, 3, 6),
                         rng.uniform(0, 1.8, 6), rng.uniform(-1.5, 1.5, 6)])
    std = rng.uniform(0, 0.2, 6)
    return pose, u_prev, u, h, std
