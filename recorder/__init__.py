"""Record, replay and watch the bus: MCAP recordings of every message as it
travelled, their replay onto the bus, Foxglove visual channels (in the
recording and live over a WebSocket), and a terminal status view.

Separate processes (`sapcope record|replay|view|status|render|track-error`);
the central layer and the bridge never import this package.
"""
