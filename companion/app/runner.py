"""Missions from the command line: fly one, compare controllers, rebuild a report.

Each run writes a directory: ``flight.mcap`` (the flight log), ``summary.json`` and the
error-vs-time figures. The summary's keys are documented in README.md; ``rms`` is taken over the
tracked window, from the end of take-off to the start of landing (and never while a failsafe holds
or lands the vehicle).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
import sys
import time
from pathlib import Path
from typing import Callable

from companion import __version__
from companion.runtime.session import FlightSession, RunResult
from companion.config import SiteConfig, VehicleConfig, load_vehicle
from companion.errors import AerograspError, ConfigError, field_error
from companion.validation import live_view_endpoint
from companion.runtime.flightlog import FlightLog, dumps_json_safe
from companion.runtime.liveview import LiveView
from companion.runtime.logview import LogScene
from companion.app.report import (DOF_KEYS, RUN_LOG_NAME, closed_by_of, comparison_table, controller_comparison, find_logs, report_from_log,
                     report_from_logs)
from companion.app.report import paper_rows as _paper_rows
from companion.app.outputs import directory_lock, prepare_output_dir, shipped_dir
from companion.app.gains import PAPER_GAINS, TUNED_PREFIX, GainSet, apply_gains
from companion.app.wiring import Backend, open_backend, simulated_truth, trial_backend, trial_conditions

RUNS_DIR = Path("runs")
LAYOUT_FILE = "aerograsp-layout.json"  # the shipped Foxglove layout


def load_checked_mission(name: str, vehicle_path: Path | None = None):
    from missions import load_mission

    cfg = load_vehicle(vehicle_path)
    return load_mission(name, vehicle=cfg)


def _choose_backend(requested: str, cfg: VehicleConfig, site: SiteConfig, say: Callable[[str], None]) -> str:
    """``auto`` probes where ``site`` says the devices are (the site file and the endpoint flags)."""
    if requested != "auto":
        return requested
    from companion.app.wiring import probe_backend

    found = probe_backend(cfg, site)
    if found == "sim":
        mocap = "NatNet server" if site.natnet_configured else "NatNet server (none configured)"
        say(f"aerograsp: no hardware found (no U2D2, Jrk, autopilot or {mocap}): running the simulator")
    return found


def fly(cfg: VehicleConfig, mission, *, backend: str = "sim", controller: str = "adaptive", seed: int = 0,
        out_dir: Path | None = None, realtime: bool = False, progress: Callable[[dict], None] | None = None,
        site: SiteConfig | None = None, truth: str = "randomized", live: tuple[str, int] | None = None,
        say: Callable[[str], None] = print, trial: int | None = None, gains: GainSet = PAPER_GAINS) -> dict:
    """Fly one mission on a backend and write its run directory; returns the summary. ``truth``
    is the simulated vehicle's (``--truth``); the hardware has its own. ``live`` (host, port)
    serves the flight to Foxglove while it flies. ``trial`` (a trial seed, sim only) flies that
    randomized trial of ``sweep`` (its truth of kind ``truth``), with its log and figures."""
    if trial is not None:
        if backend != "sim":
            raise field_error("trial", trial, f"flies on the simulator only (backend {backend!r})")
        conditions = trial_conditions(cfg, mission, trial, truth)
        seed, vehicle_truth, stem = trial, None, f"trial{trial}"

        def annotate(summary: dict) -> None:
            summary["trial"] = {**conditions.summary(cfg), **_trial_verdict(summary, mission)}
    else:
        conditions, stem, annotate = None, f"seed{seed}", None
        vehicle_truth = simulated_truth(backend, truth, cfg, seed)  # a bad truth file stops here, before any output
    out_dir = prepare_output_dir("--out", out_dir if out_dir is not None else
                                 RUNS_DIR / f"{mission.id.replace(':', '-')}-{controller}-{stem}")
    with contextlib.ExitStack() as stack:
        view = stack.enter_context(LiveView(*live)) if live is not None else None
        if view is not None:
            say(f"live view: {view.url} (Foxglove: Open connection → Foxglove WebSocket; layout: "
                f"{shipped_dir('foxglove') / LAYOUT_FILE})")
        be = trial_backend(cfg, mission, conditions, realtime) if conditions is not None else \
            stack.enter_context(open_backend(backend, cfg, mission, seed=seed, realtime=realtime, site=site,
                                             truth=vehicle_truth))
        summary = asyncio.run(_fly_with_signals(be, cfg, mission, controller=controller, seed=seed, run_dir=out_dir,
                                                progress=progress, live=view, gains=gains, annotate=annotate))
    return summary


def _trial_verdict(summary: dict, mission) -> dict:
    """A trial's success and failure kind, as ``sweep`` counts them."""
    from companion.app.sweep import classify, failure_key

    failure = classify(summary["outcome_kind"], summary["grasp"], mission)
    return {"success": failure is None,
            "failure": None if failure is None else failure_key(failure, summary["outcome_fault"])}


async def _fly_with_signals(be: Backend, cfg: VehicleConfig, mission, **kwargs) -> dict:
    """SIGINT and SIGTERM land the flight while it flies (the daemon handles its own signals);
    once it has ended they stop the process as usual."""
    loop = asyncio.get_running_loop()
    sessions: list[FlightSession] = []
    signals = (signal.SIGINT, signal.SIGTERM)

    def land(why: str) -> None:
        for session in sessions:
            session.request_land(why)

    def restore() -> None:
        for sig in signals:
            loop.remove_signal_handler(sig)

    for sig in signals:
        loop.add_signal_handler(sig, land, f"signal {signal.Signals(sig).name}")
    try:
        return await fly_session(be, cfg, mission, started=sessions.append, ended=restore, **kwargs)
    finally:
        restore()


async def fly_session(be: Backend, cfg: VehicleConfig, mission, *, controller: str, seed: int, run_dir: Path,
                      progress: Callable[[dict], None] | None = None,
                      started: Callable[[FlightSession], None] | None = None,
                      ended: Callable[[], None] | None = None, live: LiveView | None = None,
                      gains: GainSet = PAPER_GAINS, annotate: Callable[[dict], None] | None = None) -> dict:
    """Fly one :class:`FlightSession` on an open backend (``mission`` None: a takeover) and write
    its run directory — ``flight.mcap``, ``summary.json`` and the figures — as ``run``,
    ``compare`` and the daemon all do; returns the summary. ``started`` is handed the session
    before it runs (to land it on a signal or a request), ``ended`` is called once it has ended,
    before the figures are drawn. A figure that cannot be drawn is noted in the summary
    (``figures_error``); the flight and its log stand. With ``live``, its viewers see the flight.
    ``gains`` is the gain set flown, for the summary; ``annotate`` adds to the summary before it
    is written (a sweep trial's verdict)."""
    log_path = run_dir / RUN_LOG_NAME
    takeover = mission is None
    mission_id = "takeover" if takeover else mission.id
    truth_summary = be.truth_summary(cfg)
    metadata = {"mission": mission_id, "controller": controller, "backend": be.name, "seed": seed,
                "output_mode": cfg.control.output_mode, "joint_mode": cfg.joints.mode, "software": __version__,
                "vehicle": cfg.name, "takeover": takeover, "gains": gains.name}
    if truth_summary is not None:
        metadata["truth"] = truth_summary["kind"]
    log = FlightLog(log_path, metadata=metadata, scene=LogScene.of(cfg, mission), truth_objects=be.object_truth,
                    context=live.context if live is not None else None)
    try:
        session = FlightSession(cfg, mission, be.ports, controller=controller, log=log, progress=progress,
                                truth=be.truth)
        if started is not None:
            started(session)
    except BaseException:  # the session closes its log once it runs; before that, this does
        log.close()
        raise
    wall0 = time.monotonic()
    result = await session.run()
    if ended is not None:
        ended()
    result.grasp.update(be.grasp_truth())
    summary = summarize(result, mission=mission_id, backend=be.name, controller=controller,
                        output_mode=cfg.control.output_mode, joint_mode=cfg.joints.mode, seed=seed,
                        wall_time_s=time.monotonic() - wall0, log_path=log_path, truth=truth_summary)
    summary["takeover"] = takeover
    summary["gains"] = gains.as_dict()
    rig = be.rig_report()
    if rig is not None:
        summary["emulator"] = rig
    if annotate is not None:
        annotate(summary)
    if log.failure is not None:  # the flight flew; its log stopped short
        summary["log_error"] = log.failure
    if log.dropped:
        summary["log_dropped"] = log.dropped
    (run_dir / "summary.json").write_text(dumps_json_safe(summary, indent=2))
    if result.t_s.size:  # a takeover of a vehicle already down logs no tick: no figure to draw
        try:
            await asyncio.to_thread(report_from_log, log_path, run_dir)
        except (AerograspError, OSError, ValueError, TypeError, IndexError) as exc:  # a figure: the flight stands
            summary["figures_error"] = f"{type(exc).__name__}: {exc}"
            (run_dir / "summary.json").write_text(dumps_json_safe(summary, indent=2))
    return summary


def summarize(result: RunResult, *, mission: str, backend: str, controller: str, output_mode: str, joint_mode: str,
              seed: int, wall_time_s: float, log_path: Path, truth: dict | None = None) -> dict:
    grasp = dict(result.grasp)
    return {
        "mission": mission, "backend": backend, "controller": controller, "output_mode": output_mode,
        "joint_mode": joint_mode, "seed": seed,
        "sim_time_s": result.sim_time_s, "wall_time_s": wall_time_s, "outcome": result.outcome,
        "outcome_kind": result.outcome_kind, "outcome_fault": result.outcome_fault,
        "rms": {key: result.rms.get(key, math.nan) for key in DOF_KEYS},
        "grasp": {"triggered": grasp["triggered"], "t_s": grasp["t_s"], "offset_mm": grasp["offset_mm"],
                  "held": grasp["held"], "released_t_s": grasp["released_t_s"], "broke_away": grasp.get("broke_away"),
                  "object_landed_enu_m": grasp.get("object_landed_enu_m")},
        "saturated_fraction": result.saturated_fraction,
        "loop": {"rate_hz": result.loop.rate_hz, "ticks": result.loop.ticks, "overruns": result.loop.overruns},
        "truth": truth,
        "log": str(log_path),
    }


def _progress_printer(stream=None) -> Callable[[dict], None]:
    """Progress lines on ``stream``, by default whatever standard output is when a line is printed
    (stderr under ``--json -``)."""
    def show(p: dict) -> None:
        print(f"  t = {p['t_s']:6.2f} s  {p['step']:<22s} position error {100 * p['pos_error_m']:6.1f} cm",
              file=stream or sys.stdout, flush=True)
    return show


class MissionProgressBar:
    """One flight's progress as a bar over its mission steps (tqdm: redrawn in place on a
    terminal, a few lines when the output is a file), showing the simulated time, the step and
    the position error; ends with the outcome. A progress callback for :func:`fly`."""

    def __init__(self, mission, label: str, stream=None):
        from tqdm import tqdm

        self._bar = tqdm(total=len(mission.steps), desc=f"{label:>8s}", unit="step", file=stream or sys.stderr,
                         bar_format="{desc} |{bar:24}| {n_fmt}/{total_fmt} steps{postfix}", mininterval=0.2,
                         dynamic_ncols=False, leave=True)

    def __enter__(self) -> "MissionProgressBar":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._bar.close()

    def __call__(self, p: dict) -> None:
        index = p.get("step_index")
        if isinstance(index, int) and index > self._bar.n:
            self._bar.update(index - self._bar.n)
        self._bar.set_postfix_str(f"t = {p['t_s']:5.1f} s · {p['step']} · error {100 * p['pos_error_m']:4.1f} cm",
                                  refresh=False)

    def write(self, text: str) -> None:
        self._bar.write(text)

    def finish(self, outcome: str) -> None:
        self._bar.update(self._bar.total - self._bar.n)
        self._bar.set_postfix_str(outcome, refresh=True)


def _print_summary(summary: dict) -> None:
    rms = summary["rms"]
    print(comparison_table({summary["controller"]: rms}, paper_rows=_paper_rows(summary["mission"]),
                           closers={summary["controller"]: closed_by_of(summary)}), end="")
    g = summary["grasp"]
    grasp = f"grasp at {g['t_s']:.2f} s" if g["triggered"] else "no grasp"
    if g["released_t_s"] is not None:
        grasp += f", released at {g['released_t_s']:.2f} s"
    loop = summary["loop"]
    print(f"outcome: {summary['outcome']} · {grasp} · {summary['sim_time_s']:.1f} s simulated in "
          f"{summary['wall_time_s']:.1f} s · loop {loop['rate_hz']:g} Hz, {loop['ticks']} ticks, {loop['overruns']} overruns")
    rig = summary.get("emulator")
    if rig is not None and rig["behind_wall_clock"]:
        at_s = rig["max_lag_world_t_s"]
        when = f"at the emulated world's t = {at_s:.1f} s" if at_s is not None else "at an unknown time"
        print(f"the emulated vehicle fell {1e3 * rig['max_lag_s']:.0f} ms behind the wall clock ({when}): "
              "this test host was too slow for it, and this run's timing is the host's")
    if "figures_error" in summary:
        print(f"figures not drawn: {summary['figures_error']}")
    print(f"run directory: {Path(summary['log']).parent}")


def parse_controllers(flag: str, text: str) -> tuple[str, ...]:
    """A comma-separated list of distinct controllers, each one the core can build."""
    from companion.core.control import CONTROLLERS

    names = tuple(c.strip() for c in text.split(",") if c.strip())
    if not names or any(c not in CONTROLLERS for c in names) or len(set(names)) != len(names):
        raise ConfigError(f"{flag} = {text!r}: a comma-separated list of distinct names, each one of "
                          f"{', '.join(CONTROLLERS)}")
    return names


def vehicles_with_gains(args, controllers: tuple[str, ...]) -> tuple[VehicleConfig, dict[str, VehicleConfig], GainSet]:
    """The vehicle of ``--vehicle``, each controller's vehicle, and the gain set of ``--gains``:
    it replaces the gains of its own controller only, which must be one of ``controllers`` (the
    ASMC shares the paper law's Φ and Λ by its tuning rule: the vehicle file's, whatever gain set
    the paper's law flies)."""
    base = load_vehicle(args.vehicle)
    tuned, gains = apply_gains(base, "--gains", args.gains)
    if gains.controller is not None and gains.controller not in controllers:
        raise field_error("--gains", args.gains, f"holds the {gains.controller} controller's gains, and only "
                                                 f"{', '.join(controllers)} fly here")
    return base, {c: tuned if c == gains.controller else base for c in controllers}, gains


def gains_of(gains: GainSet, controller: str) -> GainSet:
    """What a controller flies with: the gain set when it is that controller's, else the paper's."""
    return gains if gains.controller == controller else PAPER_GAINS


def run_command(args) -> dict:
    _, vehicles, gains = vehicles_with_gains(args, (args.controller,))
    cfg = vehicles[args.controller]
    from missions import load_mission

    mission = load_mission(args.mission, vehicle=cfg)
    backend = _choose_backend(args.backend, cfg, args.site_config, print)
    if backend == "hardware" and args.truth is not None:
        raise ConfigError(f"--truth = {args.truth!r}: hardware was found, and the hardware is its own truth "
                          "(pass --backend sim to dry-run)")
    live = live_view_endpoint("--live", args.live) if args.live is not None else None
    realtime = args.realtime
    if live is not None and backend == "sim" and not realtime:
        print("--live: the simulator runs at the wall clock's pace, so that the view is live")
        realtime = True
    summary = fly(cfg, mission, backend=backend, controller=args.controller, seed=args.seed, out_dir=args.out,
                  realtime=realtime, progress=None if args.quiet else _progress_printer(), site=args.site_config,
                  truth=args.truth or "randomized", live=live, trial=args.trial, gains=gains_of(gains, args.controller))
    _print_summary(summary)
    return summary


def sweep_command(args) -> dict:
    """Randomized trials per controller (companion/app/sweep.py); writes ``sweep.json``, the
    table and the figures to the sweep's directory and returns the JSON document."""
    from companion.app import sweep
    from missions import load_mission

    controllers = parse_controllers("--controllers", args.controllers)
    cfg, vehicles, gains = vehicles_with_gains(args, controllers)
    mission = load_mission(args.mission, vehicle=cfg)
    plan = sweep.SweepPlan(cfg=cfg, mission=mission, controllers=controllers, trials=args.trials, seed=args.seed,
                           truth=args.truth or "randomized",
                           controller_vehicles=tuple((c, v) for c, v in vehicles.items() if v is not cfg))
    engine_name, address = _engine_choice(args)
    # the default directory names what its journal's trials were flown for, so that another sweep
    # gets its own and the same one resumes there
    variant = "".join(f"-{part}" for part in (plan.truth if plan.truth != "randomized" else None,
                                               Path(gains.name).stem if gains.controller is not None else None) if part)
    out = prepare_output_dir("--out", args.out if args.out is not None else
                             RUNS_DIR / f"sweep-{mission.id.replace(':', '-')}{variant}-seed{args.seed}")
    bar = sweep.SweepProgressBar() if not args.quiet else None
    try:
        flag = "--out" if args.out is not None else None
        with directory_lock(flag, out), contextlib.closing(sweep.SweepJournal(out, plan, flag)) as journal, \
                sweep.engine_for(engine_name, args.workers, address) as engine:
            result = sweep.run_sweep(plan, engine, bar, journal)
    finally:
        if bar is not None:
            bar.close()
    result["gains"] = gains.as_dict()
    paper = _paper_rows(mission.id)
    table = sweep.sweep_table(result, paper)
    (out / sweep.TABLE_FILE).write_text(table, encoding="utf-8")
    (out / sweep.SWEEP_FILE).write_text(dumps_json_safe(result, indent=2), encoding="utf-8")  # before the figures
    try:
        result["figures"] = [str(p) for p in sweep.sweep_figures(result, out, paper)]
    except (OSError, ValueError, TypeError) as exc:  # a figure: the trials stand
        result["figures_error"] = f"{type(exc).__name__}: {exc}"
    (out / sweep.SWEEP_FILE).write_text(dumps_json_safe(result, indent=2), encoding="utf-8")
    print(table, end="")
    print(f"{result['sim_time_s']:.0f} s simulated in {result['wall_time_s']:.0f} s · sweep directory: {out}")
    return result


def _engine_choice(args) -> tuple[str, str | None]:
    """(the sweep engine's name, the Dask scheduler's address or None) of ``--engine``, ``--dask``, ``--workers``."""
    from companion.app import sweep

    engine_name = args.engine or ("dask" if args.dask is not None else "processes")
    if args.dask is not None and engine_name != "dask":
        raise ConfigError(f"--dask = {args.dask!r}: names a Dask scheduler, so --engine must be dask (got {engine_name})")
    address = sweep.dask_address("--dask", args.dask) if args.dask is not None else None
    if address is not None and args.workers is not None:
        raise ConfigError(f"--workers = {args.workers}: sizes a local cluster; the one at --dask has its own workers")
    return engine_name, address


def tune_command(args) -> dict:
    """The gain search of companion/app/tune.py; writes the study, ``tune.json``, the table and the
    tuned gains file to the run directory and returns the JSON document."""
    from companion.app import sweep, tune
    from missions import load_mission

    _, vehicles, base_gains = vehicles_with_gains(args, (args.controller,))
    cfg = vehicles[args.controller]
    mission = load_mission(args.mission, vehicle=cfg)
    heldout_seed = args.heldout_seed if args.heldout_seed is not None else tune.default_heldout_seed(args.seed)
    setup = tune.TuneSetup(controller=args.controller, cfg=cfg, base_gains=base_gains, mission=mission,
                           budget=args.budget, trials_per_eval=args.trials_per_eval, seed=args.seed,
                           heldout_trials=args.heldout_trials, heldout_seed=heldout_seed,
                           truth=args.truth or "randomized")
    engine_name, address = _engine_choice(args)
    out = prepare_output_dir("--out", args.out if args.out is not None else
                             RUNS_DIR / f"tune-{args.controller}-{mission.id.replace(':', '-')}-seed{args.seed}")
    storage = args.storage or f"sqlite:///{(out / tune.STUDY_FILE).resolve()}"
    bar = tune.TuneProgressBar(args.controller) if not args.quiet else None
    try:
        with directory_lock("--out" if args.out is not None else None, out), \
                sweep.engine_for(engine_name, args.workers, address) as engine:
            result = tune.tune(setup, tune.sweep_evaluator(setup, engine), storage, bar, shared=args.storage is not None)
    finally:
        if bar is not None:
            bar.close()
    result["engine"], result["workers"] = engine_name, engine.workers
    result["storage"] = tune.public_storage(storage)
    gains_file = tune.write_tuned_gains(result, setup, out / f"{TUNED_PREFIX}{args.controller}.toml")
    result["gains_file"] = str(gains_file)
    table = tune.tune_table(result)
    (out / tune.TABLE_FILE).write_text(table, encoding="utf-8")
    (out / tune.TUNE_FILE).write_text(dumps_json_safe(result, indent=2), encoding="utf-8")
    print(table, end="")
    print(f"tuned gains: {gains_file} (fly them with --gains {gains_file}) · run directory: {out}")
    return result


def compare_command(args) -> dict:
    from missions import load_mission

    controllers = parse_controllers("--controllers", args.controllers)
    cfg, vehicles, gains = vehicles_with_gains(args, controllers)
    mission = load_mission(args.mission, vehicle=cfg)
    base = args.out or RUNS_DIR / f"compare-{mission.id.replace(':', '-')}-seed{args.seed}"
    grasp_expected = mission.expects_grasp
    flights = {}
    for controller in controllers:
        with MissionProgressBar(mission, controller) as bar:
            flights[controller] = fly(vehicles[controller], mission, backend="sim", controller=controller, seed=args.seed,
                                      out_dir=base / controller, progress=bar, truth=args.truth or "randomized",
                                      say=bar.write, gains=gains_of(gains, controller))
            held = ((" · object held" if flights[controller]["grasp"]["held"] else " · object NOT held")
                    if grasp_expected else "")
            bar.finish(f"{flights[controller]['outcome']}{held}")
    comparison = controller_comparison(mission.id, flights, grasp_expected=grasp_expected)
    report = report_from_logs([Path(s["log"]) for s in flights.values()], base, labels=list(flights),
                              caveats=comparison.caveats)
    print(comparison.table, end="")
    print(f"figures: {', '.join(str(p) for p in report.figures)}")
    return {**comparison.summary, "figures": [str(p) for p in report.figures]}


def report_command(args) -> dict:
    """The report of a log, a run directory or a compare directory (each run one level down),
    written beside them unless ``--out``; returns exactly what report.json holds."""
    path = Path(args.log)
    out = Path(args.out) if args.out else path if path.is_dir() else path.parent
    report = report_from_logs(find_logs(path), out)
    print(report.notice + report.table, end="")
    return report.summary
