"""``pss-drake walk``: the Go1 walks a velocity profile; writes a Meshcat replay and a plot."""

from __future__ import annotations

import argparse
from pathlib import Path

from . import add_json, emit, non_negative_int, positive_float, say, writable_folder


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("out/walk"),
        help="folder for walk.html and walk_velocity.png (default: out/walk)",
    )
    parser.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        help="seconds to simulate (default: the whole profile)",
    )
    parser.add_argument(
        "--no-meshcat", action="store_true", help="skip the Meshcat replay (faster)"
    )
    parser.add_argument(
        "--port", type=non_negative_int, default=None, help="Meshcat port (localhost)"
    )
    add_json(parser)


def main(args: argparse.Namespace) -> int:
    from pss_drake.command_profiles import walk_profile
    from pss_drake.diagrams.walk import build_walk_diagram, plot_walk, simulate_walk

    out = writable_folder(args.out)
    profile = walk_profile()
    duration = args.duration if args.duration is not None else profile.duration
    meshcat = None
    if not args.no_meshcat:
        from pss_drake.systems.meshcat_visualizer import start_meshcat

        meshcat = start_meshcat(args.port)
        say(args, f"Meshcat: {meshcat.web_url()}")
    walk = build_walk_diagram(profile, meshcat=meshcat)
    if walk.visualizer is not None:
        walk.visualizer.start_recording()
    log = simulate_walk(walk, duration)
    png = plot_walk(log, out / "walk_velocity.png")
    payload = {
        "duration": duration,
        "wall_time": log.wall_time,
        "realtime_factor": duration / log.wall_time,
        "distance_x": float(log.planar_state[-1, 0] - log.planar_state[0, 0]),
        "plot": str(png),
        "replay": None,
    }
    lines = [
        f"simulated {duration:.1f} s in {log.wall_time:.1f} s wall"
        f" ({duration / log.wall_time:.1f}x real time)"
    ]
    if walk.visualizer is not None:
        walk.visualizer.stop_recording()
        html = walk.visualizer.write_html(out / "walk.html")
        payload["replay"] = str(html)
        lines.append(f"wrote {html} (Meshcat replay)")
    lines.append(f"wrote {png} (commanded vs measured planar velocity)")
    emit(args, payload, "\n".join(lines))
    return 0
