"""`sapcope render RUN.mcap --out PNG [--at S ...]`: a recording's visual
channels drawn top-down, by our code, from the Foxglove messages in the file.

The SceneUpdate / FrameTransforms / Grid messages of the ``/viz/*`` and
``/tf`` channels are decoded with their own schemas (protobuf
FileDescriptorSets stored in the MCAP), so the picture shows exactly the
entities Foxglove shows. For each time ``--at`` (seconds from the start of
the recording; default 35 % and 70 % of it) a panel shows the scene state at
that time (every SceneUpdate up to it applied in order: entities replaced by
id, deletions honoured), the last field grid, and the trails of the bed
(``/tf``) and of every track entity up to then.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np


def message_classes(schemas: dict[str, bytes]) -> dict[str, type]:
    """Protobuf classes of the named types, from their FileDescriptorSets."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    added: set[str] = set()
    out = {}
    for name, data in schemas.items():
        for f in descriptor_pb2.FileDescriptorSet.FromString(data).file:
            if f.name not in added:
                pool.Add(f)
                added.add(f.name)
        out[name] = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    return out


def read_visual(path: str | Path) -> tuple[list[tuple[int, str, object]], int, int]:
    """The decoded visual messages ``(log_time, topic, message)`` in log order, first and last log time."""
    from recorder.mcap_io import iter_records

    raw = [(rec, enc) for rec, enc in iter_records(path, wire_only=False) if enc == "protobuf"]
    schemas: dict[str, bytes] = {}
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        if summary is not None:
            schemas = {s.name: s.data for s in summary.schemas.values() if s.encoding == "protobuf"}
    if not schemas:  # a killed recorder's file: take the schemas from the SDK
        import foxglove.messages as fm

        schemas = {f"foxglove.{n}": getattr(fm, n).get_schema().data for n in ("SceneUpdate", "FrameTransforms", "Grid")}
    classes = message_classes(schemas)
    out = [(rec.log_time, rec.key, classes[rec.schema].FromString(rec.payload)) for rec, _ in raw]
    out.sort(key=lambda x: x[0])
    if not out:
        raise ValueError(f"{path} has no visual channels (recorded with --no-viz?)")
    return out, out[0][0], out[-1][0]


def _yaw(q) -> float:
    return 2.0 * math.atan2(q.z, q.w)


def scene_at(messages, t_ns: int):
    """Entities by (topic, id), the last grid, the bed trail and track trails at ``t_ns``."""
    entities: dict[tuple[str, str], object] = {}
    grid = None
    bed_trail: list[tuple[float, float]] = []
    trails: dict[str, list[tuple[float, float]]] = {}
    for log_time, topic, msg in messages:
        if log_time > t_ns:
            break
        kind = type(msg).DESCRIPTOR.full_name
        if kind == "foxglove.SceneUpdate":
            for d in msg.deletions:
                if d.type == 1:  # ALL
                    entities = {k: v for k, v in entities.items() if k[0] != topic}
                else:
                    entities.pop((topic, d.id), None)
            for e in msg.entities:
                entities[(topic, e.id)] = e
                if topic == "/viz/tracks" and e.cylinders:
                    p = e.cylinders[0].pose.position
                    trails.setdefault(e.id, []).append((p.x, p.y))
        elif kind == "foxglove.Grid":
            grid = msg
        elif kind == "foxglove.FrameTransforms":
            for tf in msg.transforms:
                bed_trail.append((tf.translation.x, tf.translation.y))
    return entities, grid, bed_trail, trails


def _rgba(c):
    return (c.r, c.g, c.b, c.a)


def draw(ax, entities, grid, bed_trail, trails) -> None:
    from matplotlib.patches import Circle, Polygon

    if grid is not None and grid.column_count:
        values = np.frombuffer(grid.data, "<f4").reshape(-1, grid.column_count)
        values = np.ma.masked_less(values, 0.02)  # no tint where the field is ~0
        x0, y0 = grid.pose.position.x, grid.pose.position.y
        ax.imshow(values, origin="lower", cmap="Reds", vmin=0, vmax=1, alpha=0.55, zorder=1,
                  extent=(x0, x0 + grid.column_count * grid.cell_size.x, y0, y0 + values.shape[0] * grid.cell_size.y))
    order = {"/viz/site": 0, "/viz/plan": 2, "/viz/truth": 3, "/viz/bed": 4, "/viz/tracks": 5}
    for (topic, _), e in sorted(entities.items(), key=lambda kv: order.get(kv[0][0], 9)):
        z = 2 + order.get(topic, 9)
        for c in e.cubes:
            p, psi = c.pose.position, _yaw(c.pose.orientation)
            R = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
            half = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [c.size.x / 2, c.size.y / 2]
            floor = topic == "/viz/site"
            ax.add_patch(Polygon(half @ R.T + [p.x, p.y], closed=True, fc=_rgba(c.color), ec="none" if floor else "k",
                                 lw=0.8, zorder=0 if floor else z))
        for c in e.cylinders:
            ax.add_patch(Circle((c.pose.position.x, c.pose.position.y), c.size.x / 2, fc=_rgba(c.color), ec="navy",
                                lw=0.6, zorder=z))
        for s in e.spheres:
            ax.add_patch(Circle((s.pose.position.x, s.pose.position.y), s.size.x / 2, fc=_rgba(s.color), ec="none",
                                zorder=z))
        for a in e.arrows:
            psi, length = _yaw(a.pose.orientation), a.shaft_length + a.head_length
            ax.arrow(a.pose.position.x, a.pose.position.y, length * math.cos(psi), length * math.sin(psi),
                     width=0.03, head_width=0.15, color=_rgba(a.color), length_includes_head=True, zorder=z + 0.5)
        for line in e.lines:
            pts = np.array([[q.x, q.y] for q in line.points])
            if len(pts) == 0:
                continue
            if line.type == 1:  # LINE_LOOP
                pts = np.vstack([pts, pts[:1]])
            ax.plot(pts[:, 0], pts[:, 1], color=_rgba(line.color), lw=max(0.5, 30 * line.thickness), zorder=z)
        for t in e.texts:
            if topic == "/viz/site":
                ax.text(t.pose.position.x, t.pose.position.y + 0.4, t.text, fontsize=7, ha="center", zorder=z)
            elif topic == "/viz/tracks":
                ax.text(t.pose.position.x + 0.2, t.pose.position.y + 0.2, t.text, fontsize=6, zorder=z + 1)
    if bed_trail:
        b = np.array(bed_trail)
        ax.plot(b[:, 0], b[:, 1], "k--", lw=1, zorder=6, label="bed (/tf)")
    for i, (tid, pts) in enumerate(sorted(trails.items())):
        p = np.array(pts)
        ax.plot(p[:, 0], p[:, 1], "-", color="tab:blue", lw=0.6, alpha=0.5, zorder=5,
                label="track trails" if i == 0 else None)


def render(path: str | Path, out: str | Path, at_s: list[float] | None = None) -> list[float]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    messages, t0, t1 = read_visual(path)
    span = (t1 - t0) / 1e9
    at_s = at_s or [round(0.35 * span, 1), round(0.7 * span, 1)]
    fig, axes = plt.subplots(1, len(at_s), figsize=(7.5 * len(at_s), 7), squeeze=False)
    for ax, t in zip(axes[0], at_s):
        entities, grid, bed_trail, trails = scene_at(messages, t0 + int(t * 1e9))
        draw(ax, entities, grid, bed_trail, trails)
        n_tracks = sum(1 for (topic, _) in entities if topic == "/viz/tracks")
        ax.set_title(f"{Path(path).name} at t = {t:.1f} s: {n_tracks} tracks; field (red), coverage, frustums")
        ax.set_aspect("equal")
        ax.autoscale_view()
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return at_s


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sapcope render", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recording", metavar="RUN.mcap")
    p.add_argument("--out", required=True, metavar="PNG")
    p.add_argument("--at", type=float, nargs="+", default=None, metavar="S",
                   help="times [s from the recording's start] of the panels")
    args = p.parse_args(argv)
    at = render(args.recording, args.out, args.at)
    print(f"render: {args.out} (panels at {', '.join(f'{t:g}' for t in at)} s)")
    return 0
