"""``cocarry robot``: drive real (or twin) robot bases from a cocarry partner over ROS 1.

``cocarry robot run`` runs the bridge (:mod:`cocarry.robot.bridge`) for one episode: the table's
pose from motion capture, the robot end driven by ``--robot``, the human end by the joystick
(``--human joy``, the default) or by a partner (``--human SPEC``, a dry run with a simulated
person), both ends' forces turned into base twists through the calibration's admittance law and
safety limits. The episode is written to ``--out`` when the run ends (goal, obstacle, fence,
``--duration``, Ctrl+C). ``cocarry robot check-calibration FILE`` checks a calibration file and
prints how the planner's world lies on the floor.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from cocarry.partners.protocol import check_partner_spec, close_partners, make_partner
from cocarry.robot.bridge import DEFAULT_RATE_HZ, Bridge
from cocarry.robot.calibration import Calibration, load_calibration
from cocarry.sim.scenario import Scenario
from cocarry.ui.args import non_negative_int, output_dir, positive_float

JOY = "joy"

_RUN_DESCRIPTION = """\
Run the bridge for one episode: the table's pose from motion capture, the robot end driven by
--robot, the human end by the joystick (--human joy, the default) or by a partner (--human SPEC,
a dry run with a simulated person), both forces turned into base twists by the calibration's
admittance law and passed through its safety limits, 30 times a second.

The bases get zero twists when: the table pose or the joystick is older than the calibration's
watchdog_s; the joystick's dead-man button is let go (both ends stop); the e-stop topic says
stop (latched for the rest of the run: release it and start a new run); the planner has no
fresh plan; a command would take a base or the table out of the fence; the episode ends (goal,
obstacle, fence, --duration); and on Ctrl+C, SIGTERM or any error. ROS's joy_node publishes
only when the stick moves unless its autorepeat_rate parameter is set: set it above
1 / watchdog_s (e.g. 20 Hz), or a stick held still reads as stale.

The episode is written to --out when the run ends, as a cocarry episode file (source "robot").
Exit codes: 0 the run ended and was saved, 1 no pose ever arrived or the bridge failed,
2 bad input (calibration, map, partner, no ROS master), 130 Ctrl+C or SIGTERM.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "robot",
        help="drive robot bases from a partner over ROS 1 (bridge, calibration check)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    cmds = p.add_subparsers(title="robot commands", metavar="COMMAND")

    r = cmds.add_parser(
        "run",
        help="run the bridge for one episode",
        description=_RUN_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    r.add_argument("--calibration", required=True, metavar="FILE", help="calibration YAML")
    r.add_argument(
        "--robot", default="vrnn", metavar="SPEC", help="the robot end's partner (default: vrnn)"
    )
    r.add_argument(
        "--human",
        default=JOY,
        metavar="joy|SPEC",
        help="the human end: 'joy' (teleoperated with the joystick, the default) or a partner "
        "spec for a dry run (e.g. sim-human)",
    )
    r.add_argument(
        "--map",
        metavar="MAP",
        help="map set or map file whose goal and obstacles the planner uses where the "
        "calibration names none (one scenario drawn with --seed)",
    )
    r.add_argument("--seed", type=non_negative_int, default=0, help="partners' seed (default 0)")
    r.add_argument("--out", type=output_dir, required=True, metavar="DIR", help="episode folder")
    r.add_argument(
        "--duration", type=positive_float, metavar="S", help="stop after S seconds (default: none)"
    )
    r.add_argument(
        "--rate",
        type=positive_float,
        default=DEFAULT_RATE_HZ,
        metavar="HZ",
        help=f"control rate (default {DEFAULT_RATE_HZ:g}: the planner's frame rate, which its "
        "timing assumes)",
    )
    r.add_argument("--ros-master", metavar="URI", help="ROS master URI (default: $ROS_MASTER_URI)")
    r.set_defaults(func=_run, command="robot run")

    c = cmds.add_parser("check-calibration", help="check a calibration file and print its mapping")
    c.add_argument("file", metavar="FILE", help="calibration YAML")
    c.add_argument("--map", metavar="MAP", help="also print this map's scenario on the floor")
    c.add_argument("--seed", type=non_negative_int, default=0, help="scenario drawn from --map")
    c.set_defaults(func=_check, command="robot check-calibration")
    p.set_defaults(func=lambda args: p.print_help() or 2, command="robot")


def _map_scenario(map_name: str | None, seed: int) -> Scenario | None:
    if map_name is None:
        return None
    from cocarry.eval.scenarios import map_scenarios

    return Scenario.from_dict(map_scenarios(map_name, 1, seed)[0])


def _layout_lines(cal: Calibration, scenario: Scenario) -> list[str]:
    """The planner ``scenario`` on the floor, one line per item."""
    layout = cal.floor_layout(scenario)
    lines = [
        f"scenario {scenario.name or '(floor)'} on the floor (m):",
        f"  start [x, y, yaw] {[round(v, 3) for v in layout.start.tolist()]}",
        f"  goal {[round(v, 3) for v in layout.goal.tolist()]}",
    ]
    for centre, size in zip(layout.obstacles, layout.obstacle_sizes, strict=True):
        lines.append(
            f"  obstacle at {[round(v, 3) for v in centre.tolist()]} "
            f"size {[round(v, 3) for v in size.tolist()]}"
        )
    return lines


def _check(args: argparse.Namespace) -> int:
    cal = load_calibration(args.file)
    print(cal.describe())
    scenario = _map_scenario(args.map, args.seed)
    if scenario is not None or cal.goal_m is not None:
        print("\n".join(_layout_lines(cal, cal.scenario(scenario))))
    return 0


def _run(args: argparse.Namespace) -> int:
    from cocarry.robot.ros1 import Ros1Transport, RosError

    cal = load_calibration(args.calibration)
    map_scenario = _map_scenario(args.map, args.seed)
    cal.scenario(map_scenario)  # a goal is needed: a missing one is a one-line error now
    check_partner_spec(args.robot)
    teleoperated = args.human == JOY
    if not teleoperated:
        check_partner_spec(args.human)
    try:
        transport = Ros1Transport(cal, args.ros_master)
    except RosError as exc:
        print(f"cocarry robot run: error: {exc}", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    robot = human = None
    try:
        robot = make_partner(args.robot, "robot", rng)
        human = None if teleoperated else make_partner(args.human, "human", rng)
        bridge = Bridge(
            cal,
            transport,
            robot,
            human,
            scenario=map_scenario,
            rate_hz=args.rate,
            names=(args.robot, args.human),
            seed=args.seed,
            out_dir=args.out,
        )
        print(f"cocarry robot run: bridge up at {args.rate:g} Hz; Ctrl+C stops", flush=True)
        try:
            path = bridge.run(args.duration)
        except KeyboardInterrupt:
            _report(bridge)
            raise
        except (ValueError, OSError):  # bad input (a partner's bad force ...): exit 2
            raise
        except Exception as exc:
            _report(bridge)
            print(f"cocarry robot run: error: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 1
        _report(bridge)
        return 0 if path is not None else 1
    finally:
        close_partners(*(p for p in (robot, human) if p is not None))
        transport.close()


def _report(bridge: Bridge) -> None:
    lat = bridge.meta_extra()["latency_ms"]
    where = bridge.episode_path or "not written (no pose arrived)"
    p50 = "n/a" if lat["p50"] is None else f"{lat['p50']:.2f} ms"
    print(
        f"cocarry robot run: {bridge.end_reason}: {bridge.steps} steps, command latency p50 "
        f"{p50}; episode {where}",
        file=sys.stderr,
        flush=True,
    )
