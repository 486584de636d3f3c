"""The simulated hallway: the site's free-space rectangles, their walls, and drawing."""

from __future__ import annotations

from schemas.config.world import HallwayConfig
from schemas.geometry import HallwayGeometry


def hallway_geometry(cfg: HallwayConfig | None = None) -> HallwayGeometry:
    """Geometry (rectangles, walls with inward normals, inner corners) of the site's hallway."""
    return HallwayGeometry.from_config(cfg or HallwayConfig())


def draw_hallway(ax, geom: HallwayGeometry, color: str = "0.3") -> None:
    """Draw the free space (light fill) and walls (lines) on a matplotlib axis."""
    from matplotlib.patches import Rectangle

    for x0, x1, y0, y1 in geom.rects:
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor="0.96", edgecolor="none", zorder=0))
    for (a, b) in geom.walls:
        ax.plot([a[0], b[0]], [a[1], b[1]], color=color, lw=2.0, zorder=1)
