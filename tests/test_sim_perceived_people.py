"""sim.perceived_people: the planners' people seen through simulated nodes, the network delay and
the central layer's real perception loop (the tracker `sapcope central` runs)."""

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from bench.closed_loop import DEFAULT_SITE
from central_layer.perception_node import PerceptionLoop
from schemas.config import load_site
from sim.edge_frames import EdgeNodes
from sim.hallway import hallway_geometry
from sim.node_detections import covered
from sim.perceived_people import PerceivedPeople
from sim.scenarios import scenario

DT = 0.02


def _seen(delay_s: float, seed: int = 0, edge: bool = False):
    site = load_site(DEFAULT_SITE)
    sc = scenario("4p", seed)
    geom = hallway_geometry(site.hallway)
    people = sc.pedestrians(geom)
    nodes = EdgeNodes(site, people.ids.size, np.random.default_rng(seed + 2)) if edge else None
    return (PerceivedPeople(people, PerceptionLoop(site, "delay_aware"), delay_s=delay_s,
                            jitter_s=0.2 * delay_s, seed=seed + 1, edge=nodes), sc.pedestrians(geom))


@pytest.mark.parametrize("edge", [False, True], ids=["node-level detections", "edge pipeline"])
def test_tracks_follow_the_true_people_and_the_people_walk_as_without_perception(edge):
    seen, alone = _seen(0.1, edge=edge)
    errors, missed, spurious, n = [], 0, 0, 0
    for k in range(1, int(20.0 / DT) + 1):
        seen.step(DT)
        alone.step(DT)
        ids_t, truth = seen.truth()
        ids_a, st_a = alone.observe()
        np.testing.assert_array_equal(ids_t, ids_a)  # the wrapper does not disturb the people it watches
        np.testing.assert_array_equal(truth, st_a)
        if k % 5 or k * DT < 3.0:  # the planner's 10 Hz, after the people have been seen for a while
            continue
        _, hs = seen.observe()
        std = seen.position_std()
        assert hs.shape == (len(std), 5) and np.isfinite(hs).all() and (std > 0).all()
        t = truth[covered(truth[:, :2])]
        D = np.linalg.norm(hs[:, None, :2] - t[None, :, :2], axis=-1)
        r, c = linear_sum_assignment(D)
        ok = D[r, c] < 0.5
        errors += list(D[r, c][ok])
        missed += len(t) - ok.sum()
        spurious += len(hs) - ok.sum()
        n += len(t)
    assert n > 200 and seen.frames_sent >= 2 * 10 * 19  # both nodes at 10 Hz
    assert np.mean(errors) < 0.15, np.mean(errors)  # the delay is compensated (a 1.2 m/s walker moves 0.16 m in 0.13 s)
    # missed: people just entering (confirmation takes 3 frames); spurious: mostly the tracks of people
    # who have just left the scene, coasting for `tracker.output_coast_s`, and a false track now and then
    assert missed < 0.05 * n and spurious < 0.12 * n, (missed, spurious, n)


def test_nothing_is_seen_before_the_first_frames_arrive():
    seen, _ = _seen(0.4)  # within the tracker's max_latency_s
    for k in range(int(0.35 / DT)):
        seen.step(DT)
        assert len(seen.observe()[0]) == 0  # every frame still on the wire
        assert len(seen.truth()[0]) >= 1
    for k in range(int(1.5 / DT)):
        seen.step(DT)
    assert len(seen.observe()[0]) >= 1
