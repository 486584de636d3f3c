"""Each package's warm-up compiles what a live run calls: after it, live-run calls compile nothing new.

A fresh interpreter runs the package's warm-up (synthetic inputs of its own),
records every numba dispatcher's compiled signatures, then runs the calls of a
live run on the simulator's data (the edge pipeline on simulated cameras and
LiDAR; tracker steps and MPC + safety-filter steps as the timing benchmark
drives them), and lists the signatures that appeared: there must be none.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import REPO

PROBE = """
import json, sys
from numba.core.registry import CPUDispatcher

def signatures():
    out = {}
    for name, mod in list(sys.modules.items()):
        if name.split(".")[0] not in ("edge_node", "central_layer", "schemas"):
            continue
        for attr, v in list(vars(mod).items()):
            if isinstance(v, CPUDispatcher) and v.__module__ == name:
                out[name + "." + attr] = {str(s) for s in v.signatures}
    return out

%(warm)s
before = signatures()
%(live)s
after = signatures()
new = {k: sorted(v - before.get(k, set())) for k, v in after.items() if v - before.get(k, set())}
warmed = sorted(k for k, v in before.items() if v)
print(json.dumps({"new": new, "warmed": warmed}))
"""

CASES = {
    "edge": ("from edge_node.warmup import warm_edge; warm_edge()",
             "from bench.timing_edge import simulated_frames; simulated_frames(3, seed=1)",
             {"edge_node.backproject._backproject_gaussians", "edge_node.lidar.cluster._grid_components",
              "edge_node.pose.mle_kernel.newton_batch", "edge_node.pose.start_kernel.best_candidates"}),
    "central": ("from central_layer.warmup import warm_central; warm_central()",
                "from bench.timing_fusion import measure; from bench.timing_mpc import measure as mpc; "
                "measure(3, seed=1); mpc(6, 4, seed=1)",
                {"central_layer.tracking_kernel.imm_update", "central_layer.fusion_kernel.merge_multiview",
                 "central_layer.planning.qp_kernel.linearised_rollout",
                 "central_layer.planning.safety_kernel.first_safe", "edge_node.pose.mle_kernel.newton_batch"}),
}


@pytest.mark.parametrize("package", sorted(CASES))
def test_after_the_warm_up_live_run_calls_compile_nothing_new(package):
    warm, live, must = CASES[package]
    done = subprocess.run([sys.executable, "-c", PROBE % {"warm": warm, "live": live}], cwd=REPO,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert must <= set(got["warmed"]), sorted(must - set(got["warmed"]))  # the warm-up reached these kernels
    assert got["new"] == {}, f"compiled after the {package} warm-up: {got['new']}"
