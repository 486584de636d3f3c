"""`sapcope track-error RUN.mcap [--rerun OUT.mcap]`: how well a recording's
tracks follow the sim's truth, and the same for a fresh central layer re-run
on the recording's detections.

Scoring (``score_recording``), the delay benchmark's (``central_layer.track_score.Score``):
at every recorded ``Tracks`` (confirmed person tracks, state at its
``stamp_ns``) the true people at that stamp, linearly interpolated between
the two ``WorldTruth`` samples around it (ids present in both), matched by
Hungarian on distance within 0.5 m: ``de_m`` = mean position error of the
matches (the track error), ``f1``, ``recall``. Tracks before the world's
first truth sample, or farther than 0.1 s from a truth sample, are skipped.

``--rerun`` (``rerun_central``): on loopback, a fresh router, ``sapcope
central --no-plan`` and ``sapcope record --keys tracks truth`` into OUT.mcap;
then the recording's NodeDetections and WorldTruth are replayed at speed 1
with rebased stamps (``recorder.replay``); the new tracks are scored the same
way. Both rows and their ratio are printed (and written with ``--json``).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

from central_layer.track_score import Score
from recorder.replay import replay
from sapcope.launcher import Launcher, ProcessSpec, cli, free_port
from schemas.bus import Bus
from schemas.codec import decode
from schemas.config import load_site
from schemas.messages import Tracks, WorldTruth


def _truth_series(path: str | Path) -> tuple[np.ndarray, list[dict[int, np.ndarray]]]:
    from recorder.mcap_io import iter_records

    stamps, people = [], []
    for rec, _ in iter_records(path, ["sapcope/*/sim/truth"]):
        truth = decode(rec.payload, WorldTruth)
        stamps.append(truth.stamp_ns)
        people.append({int(i): np.array(p, float) for i, p in zip(truth.person_id, truth.position)})
    order = np.argsort(stamps, kind="stable")
    return np.asarray(stamps, np.int64)[order], [people[i] for i in order]


def truth_at(stamps: np.ndarray, people: list[dict[int, np.ndarray]], t_ns: int,
             max_gap_ns: int = 100_000_000) -> np.ndarray | None:
    """True positions ``(P, 2)`` at ``t_ns``: p = p_a + (t - t_a)/(t_b - t_a) (p_b - p_a)
    for each id in both neighbouring samples a <= t <= b; None when t is
    outside the samples or farther than ``max_gap_ns`` from both."""
    k = int(np.searchsorted(stamps, t_ns))
    if k == 0 or k >= len(stamps):
        return None
    ta, tb = int(stamps[k - 1]), int(stamps[k])
    if min(t_ns - ta, tb - t_ns) > max_gap_ns:
        return None
    a, b = people[k - 1], people[k]
    w = (t_ns - ta) / (tb - ta) if tb > ta else 0.0
    ids = sorted(set(a) & set(b))
    return np.array([a[i] + w * (b[i] - a[i]) for i in ids]).reshape(-1, 2)


class _Persons:
    """The confirmed person tracks of a Tracks message, as central_layer.track_score.Score reads them."""

    def __init__(self, tracks: Tracks) -> None:
        keep = (tracks.track_class == Tracks.PERSON) & tracks.confirmed
        self.state = np.asarray(tracks.state[keep], float)


def score_recording(path: str | Path, truth_path: str | Path | None = None) -> dict:
    """The tracks of ``path`` against the truth of ``truth_path`` (default the same file)."""
    from recorder.mcap_io import iter_records

    stamps, people = _truth_series(truth_path or path)
    score = Score()
    n = 0
    for rec, _ in iter_records(path, ["sapcope/*/cl/tracks"]):
        tracks = decode(rec.payload, Tracks)
        truth = truth_at(stamps, people, tracks.stamp_ns)
        if truth is None:
            continue
        score.add(_Persons(tracks), truth, np.zeros(len(truth)))
        n += 1
    row = score.row()
    row.pop("ae_deg", None)  # WorldTruth's yaw is not used here
    return {"scored_tracks_messages": n, **row}


def rerun_central(recording: str | Path, out: str | Path, site_path: str | Path | None = None, *,
                  log_dir: str | Path | None = None, speed: float = 1.0, settle_s: float = 1.0) -> dict:
    """Re-run a fresh central layer on the recording's detections (module docstring); returns replay counters."""

    out = Path(out)
    site_file = Path(site_path) if site_path else None
    if site_file is None:
        from recorder.mcap_io import read_site_metadata

        meta = read_site_metadata(recording)
        if not meta:
            raise ValueError(f"{recording} holds no site; pass --site")
        site_file = out.with_suffix(".site.toml")
        site_file.write_text(meta["toml"], encoding="utf-8")
        overrides = json.loads(meta.get("overrides") or "[]")
    else:
        overrides = []
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    common = ["--site", str(site_file), "--set", f'zenoh.connect=["{endpoint}"]']
    for o in overrides:
        if not o.startswith("zenoh."):
            common += ["--set", o]
    site = load_site(site_file, [o for o in overrides if not o.startswith("zenoh.")] +
                     [f'zenoh.connect=["{endpoint}"]'])
    with Launcher(Path(log_dir or out.parent / "rerun_logs")) as launcher:
        launcher.start(ProcessSpec("router", cli("router", "--listen", endpoint), ready_port=port))
        launcher.wait_ready()
        with Bus(site.zenoh, site=site.site, process="replay", source="mcap") as bus:
            watcher = bus.watch_alive()
            launcher.start(ProcessSpec("central", cli("central", *common, "--no-plan")))
            launcher.start(ProcessSpec("recorder", cli("record", *common, "--out", str(out), "--keys", "tracks",
                                                       "truth", "--no-viz")))
            deadline = time.monotonic() + 120
            while not {"central/cl", "recorder/rec"} <= watcher.alive():
                launcher.check()
                if time.monotonic() > deadline:
                    raise TimeoutError(f"central/recorder not alive after 120 s (logs in {launcher.log_dir})")
                time.sleep(0.1)
            time.sleep(settle_s)
            counts = replay(recording, site, speed=speed, bus=bus, stop=threading.Event(),
                            key_exprs=["sapcope/*/isn/*/detections", "sapcope/*/sim/truth"])
            time.sleep(settle_s)
            launcher.check()
        launcher.stop("recorder")
    return counts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sapcope track-error", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recording", metavar="RUN.mcap")
    p.add_argument("--rerun", metavar="OUT.mcap", default=None,
                   help="replay the recording's detections into a fresh `sapcope central` and record its tracks here")
    p.add_argument("--site", default=None, help="site TOML for the re-run (default: the one stored in the recording)")
    p.add_argument("--json", default=None, metavar="PATH", help="write the rows here")
    args = p.parse_args(argv)
    rows = {"live": score_recording(args.recording)}
    print(f"track-error: live    {rows['live']}", flush=True)
    if args.rerun:
        print("track-error: re-running central on the recorded detections (real time) ...", flush=True)
        rows["replay_counts"] = rerun_central(args.recording, args.rerun, args.site)
        rows["replayed"] = score_recording(args.rerun)
        live, again = rows["live"]["de_m"], rows["replayed"]["de_m"]
        rows["de_ratio"] = round(again / live, 4) if live else None
        print(f"track-error: replayed {rows['replayed']}", flush=True)
        print(f"track-error: de_m replayed / live = {rows['de_ratio']}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
