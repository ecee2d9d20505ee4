"""The ``pongbot`` command line. Each sub-command lives in its own module and is imported
lazily, so ``pongbot --help`` is fast and a broken optional piece cannot break the rest.

Sub-commands register in ``COMMANDS``: name -> (module, help). The module exposes
``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("app.cmd_serve", "run the appliance (simulated rig by default)"),
    "sim-tracks": ("app.cmd_sim_tracks", "generate simulated ball tracks (SPEC section 9 CSV)"),
    "eval": ("app.cmd_eval", "replay track files through the full chain and score hits"),
    "bench": ("app.cmd_bench", "benchmarks (vision, can, render, ...) with in-run baselines"),
    "train-colour": ("app.cmd_train_colour", "train the colour classifier from labelled images"),
    "can-check": ("app.cmd_can_check", "open the configured CAN bus and talk to the robot"),
    "identify": ("app.cmd_identify", "frequency-response identification experiment"),
    "calibrate": ("app.cmd_calibrate", "calibration procedures"),
    "watch": ("app.cmd_watch", "run the simulated rig in the terminal and print what it sees"),
}


class _DefaultsFormatter(argparse.HelpFormatter):
    """Appends "(default: X)" to an option's help when it has a default worth showing (not
    None / False, and the help does not already say it)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        h = action.help or ""
        d = action.default
        if d is None or d is False or d == argparse.SUPPRESS or "default" in h \
                or not action.option_strings:
            return h
        return f"{h} (default: %(default)s)"


DESCRIPTION = ("The pongbot appliance: a visual-control loop for a ping pong robot (camera "
               "on the paddle, ball prediction, CAN robot), its simulated rig, evaluation, "
               "calibration and identification. `pongbot COMMAND --help` for each command.")


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    parser = argparse.ArgumentParser(prog="pongbot", description=DESCRIPTION)
    parser.add_argument("--config", default=None, help="rig TOML (default configs/rig.toml)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    subs = {}
    for name, (_mod, help_) in COMMANDS.items():
        # every option's default in its help line
        subs[name] = sub.add_parser(name, help=help_, description=help_,
                                    formatter_class=_DefaultsFormatter)
    return parser, subs


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, subs = build_parser()
    # Find the sub-command first so only its module is imported.
    name = next((a for a in argv if a in COMMANDS), None)
    if name is None:
        # --help / -h / nothing: the help (status 0 when asked for); anything else is a
        # command that does not exist, which argparse names (status 2)
        if not argv or any(a in ("-h", "--help") for a in argv):
            parser.print_help()
            return 0 if argv else 2
        parser.parse_args(argv)  # exits 2: "invalid choice: 'foo' (choose from ...)"
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    module.add_arguments(subs[name])
    args = parser.parse_args(argv)
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as err:  # a clear one-line error for the operator, not a traceback
        from core.config import ConfigError
        from core.io.cameras import CameraError
        from core.io.can_link import RobotLinkError

        known = (ConfigError, ValueError, FileNotFoundError, OSError, RobotLinkError,
                 CameraError)
        if isinstance(err, known):
            print(f"pongbot {name}: error: {err}", file=sys.stderr)
            return 1
        raise


if __name__ == "__main__":
    raise SystemExit(main())
