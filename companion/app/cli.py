"""The ``aerograsp`` command.

Errors from the library become one line on stderr and a non-zero exit code (the error type's
``exit_code``); ``--help`` works on every subcommand. Every argument is checked, and every output
path proven writable, before anything flies.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
from pathlib import Path

from companion.errors import AerograspError, ConfigError, field_error

BACKENDS = ("auto", "sim", "emulated", "hardware")
CONTROLLERS = ("adaptive", "asmc", "pid")
SWEEP_ENGINES = ("processes", "batched", "dask")


SEED_MAX = 2**32 - 1  # the simulator's generators take any non-negative integer; 32 bits is plenty and stays printable
TRUTH_KINDS = ("randomized", "nominal")
TRUTH_HELP = ("the simulated vehicle: randomized (the default: drawn within the vehicle file's [truth] tolerances "
              "from --seed), nominal (the vehicle file exactly) or a truth file (TOML of true figures); "
              "simulator and emulator only")
JSON_HELP = "also write the result as JSON to this file (- for standard output; the text then goes to stderr)"

# What each exit code means (README: Commands); an error's own ``exit_code`` is one of these.
EXIT_CODES = {0: "success", 1: "refused or failed (the daemon said no; an unexpected device answer)",
              2: "bad input: an argument, a config, a site or a mission file", 3: "a device problem, or doctor found problems",
              4: "preflight refused arming", 5: "hardware partly attached", 6: "the mission did not complete",
              7: "no daemon on the control socket", 8: "report: not a readable flight log", 130: "interrupted"}


GAINS_HELP = ("the controller's gains: paper (the vehicle file's: the printed ones), tuned-<controller> (a set "
              "shipped from `aerograsp tune`) or a gains file")


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicle", type=Path, help="vehicle config TOML (default: the shipped S-650)")
    p.add_argument("--gains", help=GAINS_HELP)
    p.add_argument("--seed", type=int, help=f"seed of every random process in the simulator (0…{SEED_MAX}; default 0)")
    p.add_argument("--truth", help=TRUTH_HELP)
    p.add_argument("--out", type=Path, help="run directory for the log, summary and figures (default: runs/<mission>-<controller>-seed<N>)")


def _add_endpoint_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--site", type=Path, help="site file naming where the devices are (default: $AEROGRASP_SITE, "
                                             "else /etc/aerograsp/site.toml when it exists, else local defaults only)")
    p.add_argument("--mavlink", help="autopilot URL, e.g. serial:///dev/ttyAMA0:921600 or udpin://0.0.0.0:14540")
    p.add_argument("--natnet", help="NatNet server as HOST[:COMMAND_PORT[:DATA_PORT]]")
    p.add_argument("--dynamixel", help="U2D2 serial device")
    p.add_argument("--jrk", help="Jrk G2 serial device")


def _add_engine_options(p: argparse.ArgumentParser) -> None:
    """Where ``sweep``'s trials fly (``tune``'s evaluations are sweeps)."""
    p.add_argument("--engine", choices=SWEEP_ENGINES,
                   help="processes (default: local worker processes, each flying its trials one at a time), batched "
                        "(each worker flies its trials side by side in one simulated world) or dask (a local cluster "
                        "on loopback, or --dask)")
    p.add_argument("--dask", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://scheduler.example:8786")
    p.add_argument("--workers", type=int, help="local worker processes (default: this computer's cores)")


def load_site_from_args(args: argparse.Namespace):
    """The site of the endpoint options: the site file, then each endpoint flag given."""
    from companion.config import ENDPOINT_FLAGS, load_site

    return load_site(args.site, {name: getattr(args, name) for name in ENDPOINT_FLAGS})


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="aerograsp", description="Aerial grasping companion: fly, simulate, compare, report.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="fly a mission (in the simulator when no hardware is attached)")
    run.add_argument("mission", help="a built-in mission name (see `aerograsp missions`) or a mission TOML file")
    run.add_argument("--backend", choices=BACKENDS, default="auto")
    run.add_argument("--controller", choices=CONTROLLERS, default="adaptive")
    run.add_argument("--json", type=Path, help=JSON_HELP)
    run.add_argument("--realtime", action="store_true", help="run the simulator at wall-clock pace")
    run.add_argument("--quiet", action="store_true", help="no progress lines")
    run.add_argument("--live", nargs="?", const="", metavar="[HOST][:PORT]",
                     help="serve the flight live to Foxglove over a WebSocket (default 127.0.0.1:8765: this computer "
                          "only; name an address of this computer's on the lab network to serve the lab)")
    run.add_argument("--trial", type=int, metavar="SEED",
                     help="fly this randomized trial of `sweep` (its trial seed, as sweep.json lists it) on the "
                          "simulator, with its log and figures; --truth is then randomized or nominal")
    _add_run_options(run)
    _add_endpoint_options(run)

    cmp_ = sub.add_parser("compare", help="the paper's Table I for a mission: each controller on the simulator")
    cmp_.add_argument("mission")
    cmp_.add_argument("--controllers", default="adaptive,asmc", help="comma-separated, e.g. adaptive,asmc,pid")
    cmp_.add_argument("--json", type=Path, help=JSON_HELP)
    _add_run_options(cmp_)

    swp = sub.add_parser("sweep", help="many randomized trials per controller on the simulator: success rates and RMS spreads")
    swp.add_argument("mission")
    swp.add_argument("--trials", type=int, default=100, help="trials per controller (default 100)")
    swp.add_argument("--controllers", default="adaptive,asmc,pid", help="comma-separated (default adaptive,asmc,pid)")
    _add_engine_options(swp)
    swp.add_argument("--json", type=Path, help=JSON_HELP)
    swp.add_argument("--quiet", action="store_true", help="no progress bars")
    swp.add_argument("--vehicle", type=Path, help="vehicle config TOML (default: the shipped S-650)")
    swp.add_argument("--seed", type=int, default=0, help=f"the sweep's seed: trial k's own seed derives from it (0…{SEED_MAX})")
    swp.add_argument("--truth", choices=TRUTH_KINDS, help="each trial's vehicle: randomized (the default, from its "
                                                          "seed) or nominal")
    swp.add_argument("--out", type=Path, help="directory for sweep.json, the table, the figures and the trials' "
                                              "journal; the same sweep there again flies only the trials it lacks "
                                              "(default: runs/sweep-<mission>[-nominal][-<gains>]-seed<N>)")
    swp.add_argument("--gains", help=GAINS_HELP)

    tun = sub.add_parser("tune", help="search a controller's gains (Optuna) on randomized trials, judged on held-out ones")
    tun.add_argument("controller", choices=CONTROLLERS)
    tun.add_argument("--mission", default="pick-and-place", help="the mission its trials fly (default pick-and-place)")
    tun.add_argument("--budget", type=int, default=16, help="evaluations of the search (default 16)")
    tun.add_argument("--trials-per-eval", type=int, default=8,
                     help="randomized training trials per evaluation, the same ones every time (default 8)")
    tun.add_argument("--seed", type=int, default=0,
                     help=f"the training trials' sweep seed, and the sampler's (0…{SEED_MAX}; default 0)")
    tun.add_argument("--heldout-trials", type=int, default=40, help="held-out trials the result is judged on (default 40)")
    tun.add_argument("--heldout-seed", type=int, help="the held-out trials' sweep seed (default: --seed + 1)")
    tun.add_argument("--truth", choices=TRUTH_KINDS, help="each trial's vehicle: randomized (the default) or nominal")
    tun.add_argument("--gains", help="the gains the search's factors scale (default paper)")
    _add_engine_options(tun)
    tun.add_argument("--storage", metavar="URL", help="the study's database (default: sqlite in --out, so that an "
                                                      "interrupted search resumes; an RDB URL shares one study "
                                                      "between machines)")
    tun.add_argument("--vehicle", type=Path, help="vehicle config TOML (default: the shipped S-650)")
    tun.add_argument("--json", type=Path, help=JSON_HELP)
    tun.add_argument("--quiet", action="store_true", help="no progress bar")
    tun.add_argument("--out", type=Path, help="directory for the study, tune.json, the table and the tuned gains file "
                                              "(default: runs/tune-<controller>-<mission>-seed<N>)")

    sub.add_parser("missions", help="list the built-in missions")
    val = sub.add_parser("validate", help="check a mission file against the schema")
    val.add_argument("file", help="mission TOML file or built-in name")
    val.add_argument("--vehicle", type=Path)

    rep = sub.add_parser("report", help="rebuild the table and figures from a flight log")
    rep.add_argument("log", type=Path, help="an MCAP flight log (flight.mcap) or its run directory")
    rep.add_argument("--out", type=Path, help="where to write the figures (default: beside the log)")
    rep.add_argument("--json", type=Path, help=JSON_HELP)

    emu = sub.add_parser("emulate", help="run the plant at wall-clock time behind all four device emulators")
    emu.add_argument("--endpoints-json", type=Path, help="write the emulators' endpoints as JSON to this file")
    emu.add_argument("--mission", help="take the scene (start pose, objects) from this mission (default: empty floor)")
    emu.add_argument("--vehicle", type=Path, help="vehicle config TOML (default: the shipped S-650)")
    emu.add_argument("--seed", type=int, default=0, help=f"seed of every random process in the simulator (0…{SEED_MAX})")
    emu.add_argument("--truth", help=TRUTH_HELP)
    emu.add_argument("--px4-param", action="append", default=[], metavar="NAME=VALUE",
                     help="override an emulated PX4 parameter (e.g. COM_OBL_RC_ACT=5); repeatable")

    doc = sub.add_parser("doctor", help="find the attached devices, talk to each, list every problem with its fix")
    doc.add_argument("--vehicle", type=Path, help="vehicle config TOML (default: the shipped S-650)")
    doc.add_argument("--json", type=Path, help=JSON_HELP)
    _add_endpoint_options(doc)
    _add_service_parsers(sub)
    return parser


def _add_service_parsers(sub) -> None:
    srv = sub.add_parser("serve", help="the flight service: devices up, preflight while disarmed, missions on request")
    srv.add_argument("--config", type=Path, help="vehicle config TOML (default: the shipped S-650)")
    srv.add_argument("--backend", choices=BACKENDS, default="auto")
    srv.add_argument("--controller", choices=CONTROLLERS, default="adaptive")
    srv.add_argument("--seed", type=int, default=0, help=f"seed of every random process in the simulator (0…{SEED_MAX})")
    srv.add_argument("--socket", type=Path, help="control socket (default: $AEROGRASP_SOCKET, else $RUNTIME_DIRECTORY/control.sock, else /run/aerograsp/control.sock)")
    srv.add_argument("--runs-dir", type=Path, help="where each flight's run directory goes (default: $LOGS_DIRECTORY, else runs/)")
    srv.add_argument("--scene", help="sim backend: the mission whose scene the idle simulator shows (default: the first built-in)")
    _add_endpoint_options(srv)
    for name, text in (("status", "devices, estimator, mission step, failsafe, loop rate and overruns"),
                       ("start", "fly a mission on the running daemon"), ("abort", "land now"),
                       ("kill", "motors off now (asks for confirmation)"), ("logs", "the daemon's recent log lines and flight events")):
        cmd = sub.add_parser(name, help=text)
        cmd.add_argument("--socket", type=Path, help="the daemon's control socket (default as for serve)")
        cmd.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")
        if name == "start":
            cmd.add_argument("mission", help="a built-in mission name or a mission TOML file")
        if name == "kill":
            cmd.add_argument("--yes", action="store_true", help="do not ask for confirmation")
        if name == "logs":
            cmd.add_argument("--lines", type=int, default=50, help="how many lines (1…1000)")
    land = sub.add_parser("land", help="have the autopilot land the vehicle now, without the daemon "
                                       "(the service's last resort when it cannot restart)")
    land.add_argument("--config", type=Path, help="vehicle config TOML (default: the shipped S-650)")
    _add_endpoint_options(land)
    ins = sub.add_parser("install-service", help="install the systemd units and the udev rules")
    ins.add_argument("--root", type=Path, default=Path("/"), help="install below this root (for packaging and tests)")
    ins.add_argument("--dry-run", action="store_true", help="print what would be done, change nothing")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    stdout = sys.stdout
    json_to_stdout = isinstance(getattr(args, "json", None), Path) and str(args.json) == "-"
    _configure_logging(quiet=getattr(args, "quiet", False))
    try:
        _check_args(args)
        # With --json -, standard output carries the JSON alone; the text for people goes to stderr.
        with contextlib.redirect_stdout(sys.stderr) if json_to_stdout else contextlib.nullcontext():
            code, result = _dispatch(args)
        if result is not None and getattr(args, "json", None) is not None:
            from companion.runtime.flightlog import dumps_json_safe
            from companion.app.outputs import write_json

            write_json(args.json, dumps_json_safe(result, indent=2), stdout=stdout)
        return code
    except AerograspError as exc:
        print(f"aerograsp {args.command}: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"aerograsp {args.command}: interrupted", file=sys.stderr)
        return 130


def _configure_logging(quiet: bool) -> None:
    """Warnings (and, unless quiet, notices) of the library and of MAVSDK as plain lines on stderr."""
    logging.basicConfig(level=logging.ERROR if quiet else logging.WARNING, format="aerograsp: %(name)s: %(message)s",
                        stream=sys.stderr)


def _check_args(args: argparse.Namespace) -> None:
    """Every argument whose limit argparse cannot express, and every output path, before any work."""
    from companion.app.outputs import check_output_file, prepare_output_dir

    seed = getattr(args, "seed", None)
    if seed is not None and not 0 <= seed <= SEED_MAX:
        raise field_error("--seed", seed, f"must be an integer within [0, {SEED_MAX}]")
    trial = getattr(args, "trial", None)
    if trial is not None and seed is not None:
        raise field_error("--seed", seed, "does not apply with --trial: the trial's seed is its own")
    if seed is None and args.command in ("run", "compare"):
        args.seed = 0
    if trial is not None:
        if not 0 <= trial <= SEED_MAX:
            raise field_error("--trial", trial, f"must be an integer within [0, {SEED_MAX}]")
        if getattr(args, "backend", "sim") not in ("auto", "sim"):
            raise field_error("--trial", trial, f"flies on the simulator only (got --backend {args.backend})")
        if args.truth not in (None, *TRUTH_KINDS):
            raise field_error("--truth", args.truth, "must be randomized or nominal with --trial")
        args.backend = "sim"
    if args.command in ("sweep", "tune"):
        from companion.app.sweep import MAX_TRIALS, max_workers

        for flag, limit in (("trials", MAX_TRIALS), ("workers", max_workers())):
            value = getattr(args, flag, None)
            if value is not None and not 1 <= value <= limit:
                raise field_error(f"--{flag}", value, f"must be an integer within [1, {limit}]")
    heldout_seed = getattr(args, "heldout_seed", None)
    if heldout_seed is not None and not 0 <= heldout_seed <= SEED_MAX:
        raise field_error("--heldout-seed", heldout_seed, f"must be an integer within [0, {SEED_MAX}]")
    lines = getattr(args, "lines", None)
    if lines is not None and not 1 <= lines <= 1000:
        raise field_error("--lines", lines, "must be an integer within [1, 1000]")
    truth = getattr(args, "truth", None)
    if truth is not None and truth not in TRUTH_KINDS:
        from companion.config import read_toml

        if not truth.strip():
            raise field_error("--truth", truth, "must be randomized, nominal or a truth file")
        read_toml(Path(truth), "--truth file")  # readable TOML now; its figures are checked against the vehicle
    if truth is not None and getattr(args, "backend", "sim") == "hardware":
        raise field_error("--truth", truth, "applies to the simulator and the emulator only: the hardware is its own truth")
    if isinstance(getattr(args, "json", None), Path):
        check_output_file("--json", args.json)
    if getattr(args, "endpoints_json", None) is not None:
        check_output_file("--endpoints-json", args.endpoints_json)
    if getattr(args, "out", None) is not None:
        prepare_output_dir("--out", args.out)
    if hasattr(args, "mavlink"):
        args.site_config = load_site_from_args(args)  # validated on every backend, used where devices are


def _dispatch(args: argparse.Namespace) -> tuple[int, object]:
    """(exit code, the result that ``--json`` writes, or None)."""
    from companion.app import runner

    if args.command == "run":
        summary = runner.run_command(args)
        return (0 if summary["outcome_kind"] == "completed" else 6), summary
    if args.command == "compare":
        return 0, runner.compare_command(args)
    if args.command == "sweep":
        return 0, runner.sweep_command(args)
    if args.command == "tune":
        return 0, runner.tune_command(args)
    if args.command == "missions":
        from missions import builtin_missions

        for name, description in builtin_missions().items():
            print(f"{name:24s} {description}")
        return 0, None
    if args.command == "validate":
        mission = runner.load_checked_mission(args.file, args.vehicle)
        print(f"{args.file}: valid ({len(mission.steps)} steps, {mission.name})")
        return 0, None
    if args.command == "report":
        return 0, runner.report_command(args)
    if args.command == "emulate":
        return _emulate(args), None
    if args.command == "doctor":
        return _doctor(args)
    if args.command == "serve":
        from companion.app.daemon import serve_command
        return serve_command(args), None
    if args.command == "land":
        from companion.app.daemon import land_command
        return land_command(args), None
    if args.command in ("status", "start", "abort", "kill", "logs"):
        from companion.app.daemon import client_command
        return client_command(args), None
    if args.command == "install-service":
        from companion.app.daemon import install_service
        return install_service(args.root, dry_run=args.dry_run), None
    raise AssertionError(args.command)


def _emulate(args: argparse.Namespace) -> int:
    from missions import load_mission

    from companion.config import load_vehicle
    from companion.app.wiring import emulate

    cfg = load_vehicle(args.vehicle)
    mission = load_mission(args.mission, vehicle=cfg) if args.mission else None
    emulate(cfg, mission, args.seed, args.endpoints_json, _px4_params(args.px4_param), truth=args.truth or "randomized")
    return 0


def _px4_params(pairs: list[str]) -> dict[str, float]:
    from companion.validation import finite_float

    params = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or not name.strip():
            raise ConfigError(f"--px4-param = {pair!r}: must be NAME=VALUE")
        try:
            number = float(value)
        except ValueError:
            raise ConfigError(f"--px4-param {name} = {value!r}: must be a number") from None
        params[name.strip()] = finite_float(f"--px4-param {name}", number)
    return params


def _doctor(args: argparse.Namespace) -> tuple[int, dict]:
    """Exit 0 when every device was found without a problem, 3 otherwise."""
    from companion.config import load_vehicle, site_path
    from companion.app.wiring import doctor

    site_file = args.site or site_path()
    print(f"site file  {site_file if site_file is not None else 'none (local defaults; see --site)'}")
    report = doctor(load_vehicle(args.vehicle), args.site_config)
    for name, device in report.items():
        print(f"{name:10s} {'found' if device['found'] else 'NOT FOUND':9s} {device['where']}")
        for key, value in device["details"].items():
            print(f"    {key}: {value}")
        for problem in device["problems"]:
            print(f"    problem: {problem['problem']}\n      fix: {problem['fix']}")
    healthy = all(d["found"] and not d["problems"] for d in report.values())
    return (0 if healthy else 3), json.loads(json.dumps(report, default=str))


if __name__ == "__main__":
    sys.exit(main())
