"""``cocarry twin``: partners on the robots' MuJoCo physics twin, through the real ROS bridge.

Examples::

    cocarry twin --robot vrnn --human sim-human --maps unseen --episodes 5 --seed 0 \\
        --json results/twin_vrnn.json --out results/twin_vrnn --gif results/twin_vrnn.gif
    cocarry twin --robot rrt --maps wall --episodes 3 --calibration lab.yaml \\
        --ros-master http://127.0.0.1:11311/ --json J --out OUT --latency 0.02 --noise-m 0.002

For each scenario the twin (:mod:`cocarry.robot.twin_physics`: two Kobuki-sized bases holding
the table through sprung grips, among the map's obstacles on the calibration's floor) comes up
as a ROS participant that stands where the floor does (:mod:`cocarry.robot.twin_node`: motion
capture of the table out, the bases' twists in), and the bridge (:mod:`cocarry.robot.bridge`,
what ``cocarry robot run`` runs) drives it: the ``--robot`` partner at the robot end, the
``--human`` partner at the human end through the bridge's partner input, in real time, until
the goal, a collision, the fence or the step limit. The bridge records each episode under
OUT/episodes; ``--json`` gets the summary of ``cocarry eval teams`` (success, time, interaction
force, fluency; the outcome is the twin's, the floor's truth, with the bridge's own beside it) plus
the grips' spring force (N) and the command latency.

One ROS master serves the whole run: ``--ros-master URI``, or a private ``roscore`` started and
stopped here. ``--view`` opens MuJoCo's viewer when a display exists and otherwise writes each
episode's offscreen frames under OUT/frames; ``--gif`` writes the first episode's GIF (MuJoCo's
offscreen picture, or a top view drawn by cocarry's renderer where no GL context can be made;
the summary says which). The twin runs in wall-clock time: an episode takes as long as the carry.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from cocarry.ui.args import non_negative_int, output_dir, output_file, positive_float, positive_int


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "twin",
        help="partners on the robots' MuJoCo physics twin, through the ROS bridge",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--robot", default="vrnn", help="robot partner (default vrnn)")
    p.add_argument("--human", default="sim-human", help="human partner (default sim-human)")
    p.add_argument(
        "--maps",
        default="unseen",
        help="a built-in map set (train, unseen, wall, maze), a map YAML file, or data:SPLIT "
        "with --data (default unseen)",
    )
    p.add_argument("--data", type=Path, default=None, help="dataset directory (for data:SPLIT)")
    p.add_argument("--episodes", type=positive_int, default=5, help="episodes (default 5)")
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--json", type=output_file, required=True, help="where to write the summary")
    p.add_argument("--out", type=output_dir, required=True, help="directory for the episodes")
    p.add_argument(
        "--calibration",
        metavar="FILE",
        default=None,
        help="calibration YAML (default: the packaged one, the sim world as a 6 x 3 m floor)",
    )
    p.add_argument("--ros-master", metavar="URI", help="a running ROS master (default: start one)")
    p.add_argument("--view", action="store_true", help="MuJoCo's viewer, or offscreen frames")
    p.add_argument("--gif", type=output_file, default=None, help="a GIF of the first episode")
    p.add_argument(
        "--mocap-rate", type=positive_float, default=120.0, help="pose rate, Hz (default 120)"
    )
    p.add_argument(
        "--latency", type=_non_negative_float, default=0.0, help="motion-capture delay, s (0)"
    )
    p.add_argument("--noise-m", type=_non_negative_float, default=0.0, help="pose noise std, m (0)")
    p.add_argument(
        "--noise-rad", type=_non_negative_float, default=0.0, help="yaw noise std, rad (0)"
    )
    p.add_argument(
        "--max-steps",
        type=positive_int,
        default=1000,
        help="longest episode in bridge ticks (30 Hz; default 1000)",
    )
    p.set_defaults(func=run, command="twin")


def run(args: argparse.Namespace) -> int:
    from cocarry.eval.scenarios import resolve_scenarios
    from cocarry.io.atomic import atomic_write_text
    from cocarry.partners.protocol import check_partner_spec
    from cocarry.robot.calibration import load_calibration
    from cocarry.robot.ros1 import RosError
    from cocarry.robot.twin_eval import TwinSettings, run_twin_eval

    cal = load_calibration(args.calibration)
    for option, spec in (("--robot", args.robot), ("--human", args.human)):
        try:
            check_partner_spec(spec)
        except ValueError as exc:
            raise ValueError(f"{option}: {exc}") from None
    scenarios, _ = resolve_scenarios(args.maps, args.episodes, args.seed, args.data)
    settings = TwinSettings(
        mocap_rate_hz=args.mocap_rate,
        latency_s=args.latency,
        noise_m=args.noise_m,
        noise_rad=args.noise_rad,
        max_s=args.max_steps / TwinSettings().bridge_rate_hz,
    )
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))

    def progress(i: int, record: dict) -> None:
        print(
            f"cocarry twin: episode {i + 1}/{len(scenarios)} {record['scenario']}: "
            f"{record['outcome']} in {record['duration_s']:.1f} s, "
            f"grip force {record['grip_force_mean_n']:.1f} N",
            file=sys.stderr,
            flush=True,
        )

    try:
        summary = run_twin_eval(
            cal,
            args.robot,
            args.human,
            scenarios,
            seed=args.seed,
            out_dir=args.out,
            master_uri=args.ros_master,
            settings=settings,
            gif=args.gif,
            frames_dir=Path(args.out) / "frames" if args.view and not has_display else None,
            view=args.view and has_display,
            progress=progress,
        )
    except RosError as exc:
        print(f"cocarry twin: error: {exc}", file=sys.stderr)
        return 2
    summary["maps"] = args.maps
    atomic_write_text(args.json, json.dumps(summary, indent=2))
    t = summary["completion_time_mean_s"]
    print(
        f"{args.robot} with {args.human} on {args.maps} (twin, real time): success "
        f"{100 * summary['success_rate']:.1f} % of {summary['episodes']}"
        + ("" if t is None else f", {t:.2f} +/- {summary['completion_time_std_s']:.2f} s")
        + f"; grip force {summary['grip_force_mean_n']:.1f} N; command latency p99 "
        f"{summary['latency_ms_p99_max']:.1f} ms (worst episode)"
    )
    return 0
