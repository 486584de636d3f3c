"""The Foxglove layout shipped in ``deploy/foxglove/sapcope-layout.json``,
built with foxglove-sdk's layout types (``python -m recorder.layout > FILE``
writes it; a test keeps the file and this code in step).

A 3D panel in the ``world`` frame looking down on the hallway from above,
with every visual channel of ``recorder.visual`` switched on (the field grid
drawn behind the entities), and a short guide beside it.
"""

from __future__ import annotations

import sys

GUIDE = """### SAP-CoPE
**Live:** `sapcope view --site deploy/site.toml` then *Open connection* ->
Foxglove WebSocket `ws://127.0.0.1:8765`.
**Recording:** open `runs/demo/bus.mcap` (`sapcope demo --record`) or any `sapcope record` file.

- `/viz/site`: hallway, node coverage (green ok, orange silent, red gone), camera frustums
- `/viz/tracks`: central-layer tracks (cylinders; faint = tentative), heading arrows
- `/viz/bed`, `/tf`: the bed's footprint and frame; `/viz/plan`: MPC path
- `/viz/truth`: the sim's true people; `/viz/ps_field`: personal-space field (Grid)

The `sapcope/...` channels are the raw bus (msgpack; `sapcope replay` publishes them again).
"""


def layout_json() -> str:
    import foxglove.layouts as fl

    topics = {t: fl.BaseRendererSceneUpdateTopicSettings(visible=True)
              for t in ("/viz/site", "/viz/tracks", "/viz/bed", "/viz/plan", "/viz/truth")}
    topics["/viz/ps_field"] = fl.BaseRendererGridTopicSettings(visible=True, draw_behind=True)
    three = fl.ThreeDeePanel(
        title="hallway",
        config=fl.ThreeDeeConfig(
            fixed_frame="world", follow_tf="world", follow_mode="follow-none", topics=topics,
            camera_state=fl.ThreeDeeCameraState(distance=28.0, perspective=False, phi=0.0,
                                                target=(8.0, 3.0, 0.0), target_offset=(0.0, 0.0, 0.0)),
        ),
    )
    guide = fl.MarkdownPanel(title="guide", config=fl.MarkdownConfig(markdown=GUIDE))
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three), fl.SplitItem(proportion=1, content=guide)]))
    return layout.to_json()


if __name__ == "__main__":
    sys.stdout.write(layout_json() + "\n")
