"""``pss-drake cases``: list, regenerate and probe the 30 base cases."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from . import CliError, add_json, emit, say


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--regenerate",
        action="store_true",
        help="regenerate the cases from their seed and write models/cases.json",
    )
    parser.add_argument(
        "--probe",
        nargs="*",
        metavar="CASE",
        help="run the construction probe (robot absent) on these cases (all if none)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="where --regenerate writes (default: the package's models/cases.json)",
    )
    add_json(parser)


def main(args: argparse.Namespace) -> int:
    from pss_drake.scenarios import registry

    if args.regenerate:
        cases = registry.generate_all()
        from importlib.resources import files

        target = args.out or Path(str(files("pss_drake.models"))) / registry.CASES_RESOURCE
        payload = {"seed": registry.CASE_SEED, "cases": [json.loads(c.to_json()) for c in cases]}
        target.write_text(json.dumps(payload, indent=1, sort_keys=True) + "\n")
        say(args, f"wrote {len(cases)} cases to {target}")
    else:
        cases = registry.load_cases()
    rows = [
        {
            "case": c.case_id,
            "scenario": c.scenario,
            "hazardous": c.hazardous,
            "robot_speed": c.robot_speed,
            "start_x": c.start_x,
            "hazard_x": c.hazard_x,
            "horizon": c.horizon,
        }
        for c in cases
    ]
    lines = [
        f"{'case':<13} {'scenario':<9} {'hazard':<7} {'speed':>6} {'start_x':>8} "
        f"{'hazard_x':>8} {'horizon':>7}"
    ]
    lines += [
        f"{c.case_id:<13} {c.scenario:<9} {str(c.hazardous):<7} {c.robot_speed:6.2f} "
        f"{c.start_x:8.2f} {c.hazard_x:8.2f} {c.horizon:7.1f}"
        for c in cases
    ]
    if args.probe is not None:
        from pss_drake.scenarios.probe import probe

        known = {c.case_id for c in cases}
        unknown = sorted(set(args.probe) - known)
        if unknown:
            raise CliError(f"unknown cases {unknown}; known: {', '.join(sorted(known))}")
        lines += [
            "",
            f"{'case':<13} {'route time':>10} {'route x':>8} {'route y':>8} {'object':<8}"
            " inventory (id: r_j)",
        ]
        for c, row in zip(cases, rows, strict=True):
            if args.probe and c.case_id not in args.probe:
                continue
            scene = registry.scenario(c.scenario).build_scene(c)
            result = probe(scene, c.horizon)
            inventory = ", ".join(f"{o.object_id}: {o.radius:.2f}" for o in scene.objects)
            row["probe"] = {
                "route_time": result.route_time,
                "route_xy": None if result.route_xy is None else list(result.route_xy),
                "route_object": result.route_object,
                "radii": {o.object_id: o.radius for o in scene.objects},
            }
            if result.route_time is None:
                lines.append(f"{c.case_id:<13} {'never':>10} {'':>8} {'':>8} {'':<8} {inventory}")
            else:
                x, y = result.route_xy
                lines.append(
                    f"{c.case_id:<13} {result.route_time:10.2f} {x:8.2f} {y:8.2f} "
                    f"{result.route_object:<8} {inventory}"
                )
    emit(args, rows, "\n".join(lines))
    return 0
