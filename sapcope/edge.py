"""`sapcope edge`: the edge node's process shell (`edge_node.node`) with its simulated frame
source plugged in.

The node takes its frames from a `edge_node.sources.FrameSource`; the real one
(cameras + LiDAR) is its own. When the site says `perception.detector.backend =
"sim"`, this command hands it the simulator's source (`sim.edge_source`, cameras
and LiDAR rendered from the bus's WorldTruth). The simulator is imported only
then: a real node's start loads no `sim` module.
"""

from __future__ import annotations

from edge_node import node as edge_node


def sim_source(site, node, seed: int):
    """`edge_node.sources.SourceFactory` of the simulated node (imports the simulator on call)."""
    from sim.edge_source import sim_source as make  # only for backend = "sim": real nodes never load sim

    return make(site, node, seed)


def main(argv: list[str] | None = None) -> int:
    return edge_node.main(argv, sim_source=sim_source)


if __name__ == "__main__":
    raise SystemExit(main())
