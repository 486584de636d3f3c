"""`sapcope bridge`: the bed bridge's process shell (`app_layer.node`) with its simulated driver
plugged in.

The bridge drives the bed through an `app_layer.drivers.Driver`; the serial
board driver is its own. When the site says `bridge.driver = "sim"`, this
command hands it the simulator's bed plant (`sim.bed_driver`). The simulator is
imported only then: a real bridge's start loads no `sim` module.
"""

from __future__ import annotations

from app_layer import node as bridge_node


def sim_driver(site, bridge):
    """`app_layer.node.DriverFactory` of the simulated bed (imports the simulator on call)."""
    from sim.bed_driver import sim_driver as make  # only for driver = "sim": a real bridge never loads sim

    return make(site, bridge)


def main(argv: list[str] | None = None) -> int:
    return bridge_node.main(argv, sim_driver=sim_driver)


if __name__ == "__main__":
    raise SystemExit(main())
