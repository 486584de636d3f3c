"""Crowds of people who do not yield: windows of a recorded crowd and blind replays of the simulator.

- ``ETH_CSV``: the repository's copy of the ETH "eth" crowd (sim/data/crowds/README.md: provenance),
  with its free space ``ETH_FREE_SPACE`` (one rectangle around the recorded area) and a bed crossing
  the main flow (people walk along x towards the entrance at x ~ 13; the bed drives along +y at
  x = 6 from ``ETH_START`` to ``ETH_GOAL``).
- ``crowd_windows``: the busiest windows of a recording (consecutive starts on a grid, overlap bounded).
- ``blind_walkers``: the built-in social-force walkers of a scenario recorded with no bed in the
  hallway, as a replay (``t,id,x,y``): replayed, they walk through where the bed is.
- ``parse_free_space``: ``"x0,y0,x1,y1[;...]"`` -> a ``HallwayConfig`` (a replay's free space without a
  site file).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from schemas.config.world import CorridorSegment, HallwayConfig
from sim.hallway import hallway_geometry
from sim.scenarios import scenario

DATA = Path(__file__).resolve().parent / "data" / "crowds"
ETH_CSV = DATA / "eth.csv"
ETH_FREE_SPACE = "-8,-3.5,15,13.5"
ETH_START = np.array([6.0, -0.5, np.pi / 2])
ETH_GOAL = np.array([6.0, 11.0])


class FreeSpaceError(ValueError):
    """A --free-space value that is not rectangles ``x0,y0,x1,y1`` separated by ';'."""


def parse_free_space(text: str) -> HallwayConfig:
    """``"x0,y0,x1,y1[;x0,y0,x1,y1...]"`` (metres, any corner order) -> HallwayConfig."""
    segs = []
    for k, part in enumerate(p for p in text.split(";") if p.strip()):
        try:
            v = [float(x) for x in part.split(",")]
        except ValueError:
            raise FreeSpaceError(f"--free-space rectangle {k + 1} {part!r}: expected 4 numbers x0,y0,x1,y1") from None
        if len(v) != 4 or not np.isfinite(v).all():
            raise FreeSpaceError(f"--free-space rectangle {k + 1} {part!r}: expected 4 finite numbers x0,y0,x1,y1")
        x0, y0, x1, y1 = v
        try:
            segs.append(CorridorSegment(x_min=min(x0, x1), x_max=max(x0, x1), y_min=min(y0, y1), y_max=max(y0, y1)))
        except ValueError as e:
            raise FreeSpaceError(f"--free-space rectangle {k + 1} {part!r}: {e}") from None
    if not segs:
        raise FreeSpaceError(f"--free-space {text!r} holds no rectangle")
    try:
        return HallwayConfig(segments=segs)
    except ValueError as e:
        raise FreeSpaceError(f"--free-space {text!r}: {e}") from None


def free_space_override(text: str) -> str:
    """The site override ``hallway.segments=[...]`` (TOML inline tables) of a --free-space value."""
    hw = parse_free_space(text)
    tables = ",".join(f"{{x_min={s.x_min},x_max={s.x_max},y_min={s.y_min},y_max={s.y_max}}}" for s in hw.segments)
    return f"hallway.segments=[{tables}]"


def people_in_view(tracks: dict[int, np.ndarray], times: np.ndarray, dt_rec: float) -> np.ndarray:
    """Number of people present ``(T,)`` at ``times`` (a person: from its first to its last sample,
    +- dt_rec / 2; gaps not subtracted)."""
    first = np.array([tr[0, 0] for tr in tracks.values()]) - 0.5 * dt_rec
    last = np.array([tr[-1, 0] for tr in tracks.values()]) + 0.5 * dt_rec
    times = np.asarray(times, float)
    return ((first[None, :] <= times[:, None]) & (times[:, None] <= last[None, :])).sum(1)


def crowd_windows(tracks: dict[int, np.ndarray], n: int, length_s: float, *, dt_rec: float,
                  grid_s: float = 5.0, max_overlap: float = 1.0 / 3.0, min_people: float = 0.0) -> list[tuple[float, float]]:
    """Up to ``n`` windows [(t0, mean people in view)] of ``length_s`` seconds, busiest first chosen,
    returned in time order: starts on a ``grid_s`` grid, two windows overlap by at most
    ``max_overlap`` of their length, mean people in view (1 s samples) >= ``min_people``."""
    t_min = min(tr[0, 0] for tr in tracks.values())
    t_max = max(tr[-1, 0] for tr in tracks.values())
    starts = np.arange(t_min, t_max - length_s + 1e-9, grid_s)
    means = np.array([people_in_view(tracks, np.arange(s, s + length_s, 1.0), dt_rec).mean() for s in starts])
    chosen: list[tuple[float, float]] = []
    for i in np.argsort(-means, kind="stable"):
        if len(chosen) >= n or means[i] < min_people:
            break
        if all(abs(starts[i] - c) >= (1.0 - max_overlap) * length_s - 1e-9 for c, _ in chosen):
            chosen.append((float(starts[i]), float(means[i])))
    return sorted(chosen)


def blind_walkers(name: str, seed: int, duration_s: float, *, hallway=None, dt: float = 0.02,
                  record_dt: float = 0.1) -> dict[int, np.ndarray]:
    """The social-force walkers of built-in scenario ``name`` (seed) walking ``duration_s`` with no bed,
    sampled every ``record_dt``: ``{id: (T, 3) [t, x, y]}``."""

    sc = scenario(name, seed)
    peds = sc.pedestrians(hallway_geometry(hallway))
    rows: dict[int, list] = {}
    every = max(int(round(record_dt / dt)), 1)
    for k in range(int(round(duration_s / dt)) + 1):
        if k % every == 0:
            ids, st = peds.observe()
            for i, s in zip(ids, st):
                rows.setdefault(int(i), []).append((peds.t, s[0], s[1]))
        peds.step(dt, None)
    return {i: np.array(r, float) for i, r in rows.items()}
