"""The paper's tables and figures, rebuilt from flight logs alone.

* :func:`rms_per_dof` — RMS tracking error per DOF, keys ``x_m … alpha2_deg`` (metres and
  degrees), over the tracked window (end of take-off → start of landing). Attitude errors are
  wrapped to [−180°, 180°); from a log, roll and pitch are measured against the controller's
  desired attitude (``/command`` ``rpy_des_rad``), since the mission's roll/pitch reference is 0.
* The paper's Table I (scenario 1, ASMC vs the proposed law) and Table II (scenario 2, cases 1–3)
  as data, with Table I's printed % reductions. The paper truncates those to one decimal rather
  than rounding them (:data:`PAPER_REDUCTION_NOTE`).
* :func:`comparison_table` — RMS per controller and the % reduction of ``adaptive`` against
  ``asmc`` beside the paper's. A row with a caveat (a partial log, a flight that did not hold the
  object) is marked ``*`` with a note below the table, and no reduction is computed against it:
  tracking errors of a loaded and an unloaded flight, or of a whole and a partial one, do not compare.
* :func:`closed_by` — which loop closed each DOF column: the controller's ``law``, the
  ``autopilot`` (attitude mode: it closes φ and θ, and ψ too, since only ψd is sent), or the
  ``servo loop`` (the joints in position mode). Every table prints it as a row, and a column the
  law did not close gets no % reduction ("—", the reason below): the same loop flew it under both
  controllers, so its error says nothing about them.
* :func:`controller_comparison` — the ``compare`` command's table and JSON from each flight's summary.
* :func:`error_figure` — error e = actual − reference vs time, one subplot per DOF, every run
  overlaid (each thinner than the one before, so that coinciding curves show), each run's grasp
  and release marked, the RMS window shaded, each run's RMS and the paper's values in its panel
  (the paper's Figs. 6–11).
* :func:`tracking_figure` — reference against actual for x, y, z and the joints.
* :func:`flight_phases` — take-off, approach, grasp, carry, release and landing, from the events
  and mission steps of a log; every figure shades them along its top.
* :func:`report_from_logs` — all of it from MCAP logs: a text table, a JSON summary and PNGs, and
  what each log covers (where it ends, which mission steps and events it reaches).

A run's label and paper table come from the log's ``run`` metadata: ``controller`` (``adaptive``,
``asmc``, ``pid``), ``mission`` and optionally ``label``; what closed each column from its
``output_mode`` and ``joint_mode`` (when absent, :data:`DEFAULT_OUTPUT_MODE` and
:data:`DEFAULT_JOINT_MODE`). The grasp instant is the first ``grasped`` event (the sequencer's
action), else the first rise of the gripper channel's ``band_closed``. Matplotlib is used through
the Agg canvas only (no pyplot, no global backend).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from companion.errors import LogError, field_error
from companion.runtime.flightlog import FlightRecord, dumps_json_safe, read_log, to_json_safe
from companion.core.metrics import DOF_KEYS, in_report_units, rms_per_dof, tracking_error
from companion.types import Chi


# SRC: the paper's Table I (scenario 1) and Table II (scenario 2), in DOF_KEYS order.
PAPER_TABLE_I = {
    "asmc": dict(zip(DOF_KEYS, (0.16, 0.07, 0.25, 5.89, 5.86, 4.26, 2.35, 2.24))),
    "adaptive": dict(zip(DOF_KEYS, (0.07, 0.05, 0.13, 3.21, 2.81, 2.91, 1.19, 1.16))),
}
PAPER_TABLE_I_PRINTED_REDUCTION_PCT = dict(zip(DOF_KEYS, (56.2, 28.5, 48.0, 45.5, 52.0, 31.6, 49.3, 48.2)))
PAPER_TABLE_II = {
    "case1": dict(zip(DOF_KEYS, (0.09, 0.04, 0.11, 3.78, 2.41, 1.98, 1.74, 1.66))),
    "case2": dict(zip(DOF_KEYS, (0.08, 0.05, 0.13, 3.84, 2.61, 1.89, 1.53, 1.41))),
    "case3": dict(zip(DOF_KEYS, (0.10, 0.04, 0.09, 3.25, 2.13, 1.95, 1.32, 1.39))),
}
PAPER_REDUCTION_NOTE = ("The paper's % reductions are truncated to one decimal, not rounded: from its own RMS values "
                        "y computes to 28.57 (printed 28.5), yaw to 31.69 (31.6) and alpha1 to 49.36 (49.3).")
PAPER_TABLES = {"pick-and-place": PAPER_TABLE_I, "swoop-grasp": PAPER_TABLE_II}
# Table II reports the proposed law alone (no ASMC row), so the paper has no reduction for scenario 2.
PAPER_REDUCTIONS = {"pick-and-place": PAPER_TABLE_I_PRINTED_REDUCTION_PCT}
NO_PAPER_REDUCTION = "none: the paper prints no reduction for this mission"
NOT_HELD = "not a comparison: flight did not hold the object"
RUN_LOG_NAME = "flight.mcap"

LAW, AUTOPILOT, SERVO_LOOP = "law", "autopilot", "servo loop"
DEFAULT_OUTPUT_MODE = "attitude"  # the shipped mode, for a log or summary that does not say
DEFAULT_JOINT_MODE = "position"

FIGURE_SIZE_IN = (8.0, 6.0)
FIGURE_DPI = 100  # 800 × 600 px
FIGURE_GROUPS = {"position": (Chi.X, Chi.Y, Chi.Z), "attitude": (Chi.ROLL, Chi.PITCH, Chi.YAW),
                 "arm": (Chi.ALPHA1, Chi.ALPHA2)}


def closed_by(output_mode: str, joint_mode: str) -> dict[str, str]:
    """What closed each DOF column (keys ``DOF_KEYS``): ``"law"``, ``"autopilot"`` or ``"servo loop"``.

    x, y, z are always the law's. In attitude mode the autopilot closes φ, θ and ψ (the law's yaw
    term is not sent, only ψd; companion/core/control/adaptive.py); in torque mode the law closes all
    three. The joints are the law's in current mode (its τα as Goal Current) and the servos' own
    position loops' in position mode."""
    if output_mode not in ("attitude", "torque"):
        raise field_error("output_mode", output_mode, "must be 'attitude' or 'torque'")
    if joint_mode not in ("position", "current"):
        raise field_error("joint_mode", joint_mode, "must be 'position' or 'current'")
    attitude = LAW if output_mode == "torque" else AUTOPILOT
    joints = LAW if joint_mode == "current" else SERVO_LOOP
    return dict(zip(DOF_KEYS, (LAW, LAW, LAW, attitude, attitude, attitude, joints, joints)))


def closed_by_of(run: Mapping) -> dict[str, str]:
    """:func:`closed_by` of a log's ``run`` metadata or a flight summary."""
    return closed_by(str(run.get("output_mode") or DEFAULT_OUTPUT_MODE), str(run.get("joint_mode") or DEFAULT_JOINT_MODE))


def withheld_reduction(closers: Mapping[str, Mapping[str, str]], baseline: str = "asmc",
                       proposed: str = "adaptive") -> dict[str, str]:
    """The columns whose % reduction is not a controller result, each with why: a loop other than
    the law closed it in either row (none unless both rows are there)."""
    out: dict[str, str] = {}
    if not {proposed, baseline} <= closers.keys():
        return out
    for key in DOF_KEYS:
        loops = {label: closers[label][key] for label in (proposed, baseline)}
        if set(loops.values()) == {LAW}:
            continue
        if len(set(loops.values())) == 1:
            out[key] = f"closed by the {next(iter(loops.values()))} under both controllers: not a controller result"
        else:
            out[key] = "closed by " + " and ".join(f"the {loop} for {label}" for label, loop in loops.items()) + \
                ": not like for like"
    return out


def percent_reduction(baseline: Mapping[str, float], proposed: Mapping[str, float]) -> dict[str, float]:
    """100·(baseline − proposed)/baseline per DOF, exact; NaN where the baseline error is zero."""
    return {k: 100.0 * (baseline[k] - proposed[k]) / baseline[k] if baseline[k] else math.nan for k in DOF_KEYS}


def truncate(value: float, decimals: int = 1) -> float:
    """Cut to ``decimals`` places as the paper printed; a hair of tolerance absorbs float error
    (0.12/0.25 is 47.999…)."""
    scale = 10.0**decimals
    return math.floor(value * scale + 1e-9) / scale


def _fmt(value: float | None, decimals: int) -> str:
    return f"{value:.{decimals}f}" if value is not None and math.isfinite(value) else "—"


def _withheld_lines(withheld: Mapping[str, str]) -> list[str]:
    """The reason under the reduction row for each group of columns shown "—" for the same reason."""
    by_reason: dict[str, list[str]] = {}
    for key, why in withheld.items():
        by_reason.setdefault(why, []).append(key)
    return [f"— in % reduction, {', '.join(keys)}: {why}" for why, keys in by_reason.items()]


def _rms_decimals(key: str) -> int:
    return 3 if key.endswith("_m") else 2


def paper_rows(mission_id: str) -> dict[str, dict[str, float]]:
    """The paper's RMS rows for a mission id: Table I for ``pick-and-place``, the case's row of
    Table II for ``swoop-grasp:caseN`` (every case without one); none for any other mission."""
    name, _, variant = mission_id.partition(":")
    table = PAPER_TABLES.get(name, {})
    if variant:
        return {variant: table[variant]} if variant in table else {}
    return dict(table)


def paper_reduction(mission_id: str) -> dict[str, float] | None:
    """The paper's printed % reduction for a mission id; None where the paper prints none."""
    return PAPER_REDUCTIONS.get(mission_id.partition(":")[0])


def comparable_reduction(rows: Mapping[str, Mapping[str, float]], caveats: Mapping[str, str],
                         baseline: str = "asmc", proposed: str = "adaptive",
                         withheld: Mapping[str, str] | None = None) -> dict[str, float | None]:
    """The % reduction of ``proposed`` against ``baseline``, None in the ``withheld`` columns; empty
    unless both rows are present and neither has a caveat."""
    if baseline in rows and proposed in rows and not {baseline, proposed} & caveats.keys():
        reduction = percent_reduction(rows[baseline], rows[proposed])
        return {k: None if k in (withheld or {}) else v for k, v in reduction.items()}
    return {}


def _closed_by_lines(closers: Mapping[str, Mapping[str, str]], label_width: int) -> list[str]:
    """One "closed by" row when every run was closed alike, else one per run."""
    distinct = {tuple(c[k] for k in DOF_KEYS) for c in closers.values()}
    titled = [("closed by", next(iter(closers.values())))] if len(distinct) == 1 else \
        [(f"closed by, {label}", c) for label, c in closers.items()]
    return [f"{title:<{label_width}}" + "".join(f"{c[k]:>12}" for k in DOF_KEYS) for title, c in titled]


def comparison_table(rows: Mapping[str, Mapping[str, float]], *, paper_rows: Mapping[str, Mapping[str, float]] | None = None,
                     baseline: str = "asmc", proposed: str = "adaptive",
                     paper_reduction: Mapping[str, float] | None = None, caveats: Mapping[str, str] | None = None,
                     closers: Mapping[str, Mapping[str, str]] | None = None) -> str:
    """RMS per DOF of each run; the % reduction of ``proposed`` against ``baseline`` (when both are
    present) beside the paper's printed one (``paper_reduction``, None where the paper prints none);
    the paper's own rows when ``paper_rows`` is given. ``caveats`` maps a row's label to why it is
    not like for like: the row is marked ``*``, the reason printed below the table, and no reduction
    is computed against it. ``closers`` maps a row's label to :func:`closed_by` of its flight: the
    table says which loop closed each column, and a column the law did not close gets "—" for a
    reduction, with the reason below."""
    caveats = {label: why for label, why in (caveats or {}).items() if label in rows}
    closers = {label: c for label, c in (closers or {}).items() if label in rows}
    names = {label: f"{label} *" if label in caveats else label for label in rows}
    label_width = max([len("% reduction, paper (printed)")] + [len(n) + 8 for n in names.values()]
                      + [len(f"closed by, {label}") for label in closers])
    head = " " * label_width + "".join(f"{k:>12}" for k in DOF_KEYS)
    title = "RMS tracking error over the tracked window (end of take-off to start of landing)"
    if caveats:
        title += ": rows marked * are not like for like, see below"
    lines = [title, head]
    for label, rms in rows.items():
        lines.append(f"{names[label]:<{label_width}}" + "".join(f"{_fmt(rms[k], _rms_decimals(k)):>12}" for k in DOF_KEYS))
    if closers:
        lines += _closed_by_lines(closers, label_width)
    withheld = withheld_reduction(closers, baseline, proposed)
    if baseline in rows and proposed in rows:
        ours_label = f"% reduction, {proposed} vs {baseline}"
        ours = comparable_reduction(rows, caveats, baseline, proposed, withheld)
        if ours:
            lines.append(f"{ours_label:<{label_width}}" + "".join(f"{_fmt(ours[k], 2):>12}" for k in DOF_KEYS))
            lines += _withheld_lines(withheld)
        else:
            marked = " and ".join(label for label in (proposed, baseline) if label in caveats)
            lines.append(f"{ours_label:<{label_width}}  not computed: {marked} marked *")
        if paper_reduction is None:
            lines.append(f"{'% reduction, paper':<{label_width}}  {NO_PAPER_REDUCTION}")
        else:
            lines.append(f"{'% reduction, paper (printed)':<{label_width}}" + "".join(f"{paper_reduction[k]:>12.1f}" for k in DOF_KEYS))
            lines.append(PAPER_REDUCTION_NOTE)
    if paper_rows:
        for label, rms in paper_rows.items():
            lines.append(f"{'paper ' + label:<{label_width}}" + "".join(f"{_fmt(rms[k], _rms_decimals(k)):>12}" for k in DOF_KEYS))
    lines += [f"* {label}: {why}" for label, why in caveats.items()]
    return "\n".join(lines) + "\n"


# --- the compare command ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Comparison:
    table: str
    caveats: dict[str, str]  # controller -> why its row is not a comparison
    summary: dict  # what ``compare --json`` writes (the figures are the caller's)


def flight_caveat(summary: Mapping, grasp_expected: bool) -> str | None:
    """Why one flight's RMS does not compare with a whole flight of its mission, or None."""
    if summary["outcome_kind"] != "completed":
        return f"not a comparison: the flight did not complete ({summary['outcome']})"
    if grasp_expected and not summary["grasp"]["held"]:
        return NOT_HELD
    return None


def controller_comparison(mission_id: str, flights: Mapping[str, Mapping], *, grasp_expected: bool) -> Comparison:
    """The table and JSON of one mission flown by each controller, from each flight's summary (as
    ``runner.fly`` returns it). ``grasp_expected``: the mission waits for a grasp, so a flight that
    never held the object flew a different load and is not a comparison."""
    caveats = {c: why for c, s in flights.items() if (why := flight_caveat(s, grasp_expected)) is not None}
    rms = {c: s["rms"] for c, s in flights.items()}
    closers = {c: closed_by_of(s) for c, s in flights.items()}
    withheld = withheld_reduction(closers)
    table = comparison_table(rms, paper_rows=paper_rows(mission_id), paper_reduction=paper_reduction(mission_id),
                             caveats=caveats, closers=closers)
    rows = {c: {"rms": s["rms"], "outcome": s["outcome"], "caveat": caveats.get(c),
                "grasp": {"triggered": s["grasp"]["triggered"], "held": s["grasp"]["held"]}} for c, s in flights.items()}
    summary = {"mission": mission_id, "rows": rows, "closed_by": closers,
               "reduction_pct": comparable_reduction(rms, caveats, withheld=withheld), "reduction_withheld": withheld}
    return Comparison(table=table, caveats=caveats, summary=summary)


# --- runs from logs --------------------------------------------------------------------------------

@dataclass(frozen=True)
class RunErrors:
    label: str
    t_s: np.ndarray  # (N,)
    error: np.ndarray  # (N, 8), metres and degrees
    tracked: np.ndarray  # (N,) bool
    grasp_t_s: float | None
    rms: dict[str, float]
    release_t_s: float | None = None  # the release routine's end: the object let go
    actual: np.ndarray | None = None  # (N, 8) the state the error is taken of, metres and degrees
    reference: np.ndarray | None = None  # (N, 8) the reference it is taken against, metres and degrees
    phases: tuple[tuple[str, float, float], ...] = ()  # (name, start, end) of each phase of the flight


def _grasp_time(record: FlightRecord) -> float | None:
    for event in record.events:
        if event.kind == "grasped":
            return event.t_s
    gripper = record.channels.get("gripper", {})
    closed = gripper.get("band_closed")
    if closed is not None and closed.dtype == bool:
        rises = np.flatnonzero(closed[1:] & ~closed[:-1]) + 1
        if rises.size:
            return float(gripper["t_s"][rises[0]])
    return None


def _release_time(record: FlightRecord) -> float | None:
    return next((event.t_s for event in record.events if event.kind == "release_done"), None)


def _tracked_mask(record: FlightRecord, t_s: np.ndarray, flags: np.ndarray | None) -> np.ndarray:
    if flags is not None and flags.dtype == bool:
        return flags
    kinds = {e.kind: e.t_s for e in reversed(record.events)}  # the first of each kind wins
    start, end = kinds.get("takeoff_done", -math.inf), kinds.get("land_started", math.inf)
    return (t_s >= start) & (t_s < end)


def run_errors(record: FlightRecord, label: str | None = None, source: str = "estimate") -> RunErrors:
    """The tracking error of one run: ``source`` is ``"estimate"`` (what the paper measured with
    its mocap) or ``"truth"`` (the simulator's)."""
    ref, state = record["reference"], record[source]
    t_s, i_ref, i_state = np.intersect1d(ref["t_s"], state["t_s"], assume_unique=True, return_indices=True)
    chi_ref = ref["chi"][i_ref].copy()
    command = record.channels.get("command", {})
    if "rpy_des_rad" in command:
        # The mission's roll/pitch reference is 0; the attitude the controller asked for is the one
        # to track (NaN on ticks without a command, e.g. an autopilot landing).
        _, i_t, i_cmd = np.intersect1d(t_s, command["t_s"], assume_unique=True, return_indices=True)
        chi_ref[:, Chi.ROLL_PITCH] = np.nan
        chi_ref[i_t, Chi.ROLL_PITCH] = command["rpy_des_rad"][i_cmd, :2]
    flags = ref.get("tracked")
    tracked = _tracked_mask(record, t_s, flags[i_ref] if flags is not None else None)
    chi = state["chi"][i_state]
    return RunErrors(label=label or str(record.run.get("label") or record.run.get("controller") or record.path.stem),
                     t_s=t_s, error=in_report_units(tracking_error(chi, chi_ref)), tracked=tracked,
                     grasp_t_s=_grasp_time(record), rms=rms_per_dof(chi, chi_ref, tracked),
                     release_t_s=_release_time(record), actual=in_report_units(chi), reference=in_report_units(chi_ref),
                     phases=flight_phases(record))


PHASES = ("take-off", "approach", "grasp", "carry", "release", "landing")
_PHASE_COLOURS = dict(zip(PHASES, ("#9ecae1", "#a1d99b", "#fdae6b", "#bcbddc", "#fc9272", "#bdbdbd")))


def flight_phases(record: FlightRecord) -> tuple[tuple[str, float, float], ...]:
    """The flight's phases from its events and mission steps, each (name, start, end):
    take-off (to ``takeoff_done``), approach, grasp (the mission step in which the band closed),
    carry (to ``release_start``), release (to ``land_started``), landing (to the last tick).
    A flight without a grasp has no grasp or carry; one without a release no release."""
    ref = record["reference"]
    t_s = ref["t_s"]
    if not t_s.size:
        return ()
    first = {}
    for event in record.events:
        first.setdefault(event.kind, event.t_s)
    starts = [("take-off", float(t_s[0]))]
    if "takeoff_done" in first:
        starts.append(("approach", first["takeoff_done"]))
    grasp = _grasp_time(record)
    steps = ref.get("step_index")
    if grasp is not None and steps is not None:
        k = min(int(np.searchsorted(t_s, grasp)), t_s.size - 1)
        in_step = np.flatnonzero(steps == steps[k])
        starts.append(("grasp", float(t_s[in_step[0]])))
        after = np.flatnonzero((steps != steps[k]) & (t_s > t_s[in_step[-1]] - 1e-9))
        if after.size:
            starts.append(("carry", float(t_s[after[0]])))
    if "release_start" in first:
        starts.append(("release", first["release_start"]))
    if "land_started" in first:
        starts.append(("landing", first["land_started"]))
    kept = []  # in the phases' own order; one out of it (a grasp in the step of the release) is left out
    for name, start in starts:
        if not kept or start >= kept[-1][1]:
            kept.append((name, start))
    starts = kept
    ends = [t for _, t in starts[1:]] + [float(t_s[-1])]
    return tuple((name, start, end) for (name, start), end in zip(starts, ends) if end > start)


# --- figures ---------------------------------------------------------------------------------------

def error_figure(runs: Sequence[RunErrors], group: str, title: str = "",
                 paper: Mapping[str, Mapping[str, float]] | None = None) -> Figure:
    """Error e = actual − reference vs time of one DOF group (``position``, ``attitude``,
    ``arm``), runs overlaid (each thinner than the one before, so that coinciding curves all
    show), each run's grasp a dashed and its release a dotted vertical line in its colour, the
    first run's phases as a strip along the top, its tracked window (where the RMS is taken)
    shaded, and each run's RMS and the paper's rows (``paper``, label → row) in each panel."""
    dofs = FIGURE_GROUPS[group]
    fig, axes = _panels(len(dofs))
    window = _tracked_span(runs[0]) if runs else None
    for ax, dof in zip(axes, dofs):
        key = DOF_KEYS[dof]
        name, unit = key.rsplit("_", 1)
        if window is not None:
            ax.axvspan(*window, color="0.93", zorder=0, label="RMS window" if ax is axes[0] else None)
        _phase_strip(ax, runs[0].phases if runs else (), labelled=ax is axes[0])
        rms_lines = []
        for k, run in enumerate(runs):
            colour = f"C{k}"
            ax.plot(run.t_s, run.error[:, dof], color=colour, linewidth=max(2.4 - 0.7 * k, 0.6), label=run.label)
            _event_lines(ax, run, colour)
            value = run.rms.get(key)
            if value is not None and math.isfinite(value):
                rms_lines.append(f"RMS {run.label}: {_fmt(value, _rms_decimals(key))} {unit}")
        rms_lines += [f"paper {label}: {_fmt(row[key], _rms_decimals(key))} {unit}" for label, row in (paper or {}).items()]
        if rms_lines:
            ax.text(0.005, 0.90, "\n".join(rms_lines), transform=ax.transAxes, va="top", fontsize="x-small",
                    bbox={"facecolor": "white", "alpha": 0.7, "linewidth": 0})
        ax.set_ylabel(f"e_{name} ({unit})")
        ax.grid(True, linewidth=0.3)
    return _finished(fig, axes, title or f"{group} tracking error, e = actual − reference (dashed: grasp, dotted: release)")


TRACKING_GROUPS = {"position": (Chi.X, Chi.Y, Chi.Z), "arm": (Chi.ALPHA1, Chi.ALPHA2)}


def tracking_figure(runs: Sequence[RunErrors], group: str, title: str = "") -> Figure:
    """Reference (black, dashed) against actual (each run in its colour) vs time for x, y, z
    (``position``) or the joints (``arm``), with the phases and the grasp and release marked."""
    dofs = TRACKING_GROUPS[group]
    fig, axes = _panels(len(dofs))
    for ax, dof in zip(axes, dofs):
        name, unit = DOF_KEYS[dof].rsplit("_", 1)
        _phase_strip(ax, runs[0].phases if runs else (), labelled=ax is axes[0])
        for k, run in enumerate(runs):
            ax.plot(run.t_s, run.actual[:, dof], color=f"C{k}", linewidth=max(2.0 - 0.6 * k, 0.6), label=f"{run.label}")
            _event_lines(ax, run, f"C{k}")
        if runs:
            ax.plot(runs[0].t_s, runs[0].reference[:, dof], color="black", linestyle="--", linewidth=0.9,
                    label="reference")
        ax.set_ylabel(f"{name} ({unit})")
        ax.grid(True, linewidth=0.3)
    return _finished(fig, axes, title or f"{group}: reference against actual (dashed: grasp, dotted: release)")


def _panels(n: int) -> tuple[Figure, Sequence]:
    """An 800 × 600 figure of ``n`` panels stacked on one time axis (the Agg canvas, no pyplot)."""
    fig = Figure(figsize=FIGURE_SIZE_IN, dpi=FIGURE_DPI)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]


def _finished(fig: Figure, axes: Sequence, title: str) -> Figure:
    """The legend above the data, the title, the time axis named, laid out."""
    axes[0].legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=4, fontsize="small", frameon=False)
    fig.suptitle(title, fontsize="medium")
    axes[-1].set_xlabel("t (s)")
    fig.tight_layout()
    return fig


def _event_lines(ax, run: RunErrors, colour: str) -> None:
    if run.grasp_t_s is not None:
        ax.axvline(run.grasp_t_s, color=colour, linestyle="--", linewidth=0.9)
    if run.release_t_s is not None:
        ax.axvline(run.release_t_s, color=colour, linestyle=":", linewidth=1.2)


def _phase_strip(ax, phases: Sequence[tuple[str, float, float]], labelled: bool) -> None:
    """Each phase a coloured band along the top of the panel, named on the top panel."""
    for name, start, end in phases:
        ax.axvspan(start, end, ymin=0.93, ymax=1.0, color=_PHASE_COLOURS[name], zorder=1, linewidth=0)
        if labelled:
            ax.text(0.5 * (start + end), 0.965, name, transform=ax.get_xaxis_transform(), ha="center", va="center",
                    fontsize="xx-small", clip_on=True)


def _tracked_span(run: RunErrors) -> tuple[float, float] | None:
    """From the first to the last tracked tick."""
    ticks = run.t_s[np.asarray(run.tracked, dtype=bool)]
    return (float(ticks[0]), float(ticks[-1])) if ticks.size else None


def save_png(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    fig.savefig(path, format="png", dpi=FIGURE_DPI)
    return path


# --- what a log covers ----------------------------------------------------------------------------

@dataclass(frozen=True)
class LogCoverage:
    """How much of its flight a log holds."""

    truncation: str | None  # why the reading stopped short of the footer; None for a whole log
    span_s: tuple[float, float]  # first and last tick
    steps: tuple[tuple[int | None, str, float], ...]  # (index, name, first tick) of each mission step reached
    events: tuple[tuple[str, float], ...]  # (kind, t_s), in order

    @property
    def landing_reached(self) -> bool:
        return any(kind == "land_started" for kind, _ in self.events)


def _step_index(value) -> int | None:
    if isinstance(value, (int, np.integer)) or (isinstance(value, (float, np.floating)) and math.isfinite(value)):
        return int(value)
    return None  # a tick without a sequencer (a takeover)


def log_coverage(record: FlightRecord) -> LogCoverage:
    ref = record["reference"]
    t_s = ref["t_s"]
    indices = ref.get("step_index", np.full(t_s.shape, None, dtype=object))
    names = ref.get("step", np.full(t_s.shape, "", dtype=object))
    first_tick: dict[tuple[int | None, str], float] = {}
    for index, name, t in zip(indices, names, t_s):
        first_tick.setdefault((_step_index(index), str(name)), float(t))
    return LogCoverage(truncation=record.truncation, span_s=(float(t_s[0]), float(t_s[-1])),
                       steps=tuple((index, name, t) for (index, name), t in first_tick.items()),
                       events=tuple((e.kind, e.t_s) for e in record.events))


def _step_text(step: tuple[int | None, str, float]) -> str:
    index, name, _ = step
    return f'step {index} "{name}"' if index is not None else f'"{name}"'


def _window_text(window: tuple[float, float] | None) -> str:
    return f"{window[0]:.2f}–{window[1]:.2f} s" if window is not None else "no tick"


def coverage_caveat(coverage: LogCoverage, window: tuple[float, float] | None) -> str | None:
    """Why a run's RMS from this log does not stand for its whole flight, or None."""
    end_s, last = coverage.span_s[1], _step_text(coverage.steps[-1])
    if not coverage.landing_reached:
        # the tracked window runs to the start of landing: without it, the window ends with the log
        if coverage.truncation is not None:
            return f"PARTIAL LOG: it ends at {end_s:.2f} s, in {last}, before landing; RMS over {_window_text(window)} only"
        return f"not a whole flight: it never reached its landing step (the log ends at {end_s:.2f} s, in {last})"
    timeout = next(((kind, t) for kind, t in coverage.events if kind in ("grasp_timeout", "grasp_timeout_abort")), None)
    if timeout is not None:
        return f"{NOT_HELD} ({timeout[0]} at {timeout[1]:.2f} s)"
    return None


def coverage_notice(label: str, path: Path, coverage: LogCoverage) -> str:
    """What the log of one run covers, for the screen: one line for a whole log, more for a partial one."""
    start_s, end_s = coverage.span_s
    last = _step_text(coverage.steps[-1])
    if coverage.truncation is None:
        return f"{label}: {path}: whole log, {start_s:.2f}–{end_s:.2f} s, {len(coverage.steps)} mission steps, the last {last}\n"
    landing = ("after landing started: the tracked window is whole" if coverage.landing_reached
               else "before landing: the tracked window ends with the log")
    steps = ", ".join(f"{_step_text(step)} {step[2]:.2f} s" for step in coverage.steps)
    events = ", ".join(f"{kind} {t:.2f} s" for kind, t in coverage.events) or "none"
    return (f"{label}: INCOMPLETE LOG {path}: {coverage.truncation}\n"
            f"  it ends at t = {end_s:.2f} s, in {last}, {landing}\n"
            f"  steps reached: {steps}\n"
            f"  events reached: {events}\n")


# --- the whole report ------------------------------------------------------------------------------

@dataclass(frozen=True)
class Report:
    rms: dict[str, dict[str, float]]
    table: str
    notice: str  # what each log covers, for the screen
    summary: dict  # exactly what report.json holds
    figures: tuple[Path, ...]
    table_path: Path
    summary_path: Path


def _unique_labels(records: Sequence[FlightRecord], labels: Sequence[str] | None) -> list[str]:
    if labels is not None:
        return list(labels)
    names = [str(r.run.get("label") or r.run.get("controller") or r.path.stem) for r in records]
    return [f"{n} ({r.path.stem})" if names.count(n) > 1 else n for n, r in zip(names, records)]


def _flight_record(path: str | Path, source: str) -> FlightRecord:
    """The log at ``path``, or LogError when it holds no tick to report on."""
    record = read_log(path)
    for channel in ("reference", source):
        if channel not in record:
            why = record.truncation or "not an aerograsp flight log"
            raise LogError(f"{record.path}: no /{channel} messages, nothing to report ({why})")
    return record


def find_logs(path: str | Path) -> list[Path]:
    """The flight logs a report of ``path`` covers: the file itself, a run directory's log, or the
    log of each run directory one level down (the directory ``compare`` writes)."""
    path = Path(path)
    if not path.is_dir():
        return [path]  # read_log says what is wrong with it, if anything
    if (path / RUN_LOG_NAME).exists():
        return [path / RUN_LOG_NAME]
    below = sorted(path.glob(f"*/{RUN_LOG_NAME}"))
    if not below:
        raise LogError(f"{path}: no {RUN_LOG_NAME} in this directory or the ones below it; "
                       f"pass a flight log or a run directory")
    return below


def report_from_logs(paths: Sequence[str | Path], out_dir: str | Path, labels: Sequence[str] | None = None,
                     source: str = "estimate", caveats: Mapping[str, str] | None = None) -> Report:
    """Table, JSON summary and figures of one or more runs, from their logs alone. ``caveats`` adds
    what the caller knows and the logs do not (e.g. the simulator's truth that the object was not
    held), by label."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    records = [_flight_record(p, source) for p in paths]
    runs = [run_errors(r, label, source) for r, label in zip(records, _unique_labels(records, labels))]
    coverages = [log_coverage(r) for r in records]
    windows = [_tracked_span(run) for run in runs]
    notes = {}
    for run, coverage, window in zip(runs, coverages, windows):
        why = "; ".join(w for w in ((caveats or {}).get(run.label), coverage_caveat(coverage, window)) if w)
        if why:
            notes[run.label] = why
    missions = [str(r.run.get("mission", "")) for r in records]
    mission_names = {m.partition(":")[0] for m in missions}
    paper = {label: row for m in dict.fromkeys(missions) for label, row in paper_rows(m).items()}
    rows = {run.label: run.rms for run in runs}
    closers = {run.label: closed_by_of(record.run) for run, record in zip(runs, records)}
    withheld = withheld_reduction(closers)
    table = comparison_table(rows, paper_rows=paper, caveats=notes, closers=closers,
                             paper_reduction=paper_reduction(missions[0]) if len(mission_names) == 1 else None)
    table_path = out / "rms_table.txt"
    table_path.write_text(table, encoding="utf-8")
    figures = []
    for group in FIGURE_GROUPS:
        fig = error_figure(runs, group, paper=paper, title=f"{missions[0] or 'run'}: {group} tracking error, "
                                                           "e = actual − reference (dashed: grasp, dotted: release)")
        figures.append(save_png(fig, out / f"errors_{group}.png"))
    for group in TRACKING_GROUPS:
        fig = tracking_figure(runs, group, title=f"{missions[0] or 'run'}: {group}, reference against actual "
                                                 "(dashed: grasp, dotted: release)")
        figures.append(save_png(fig, out / f"tracking_{group}.png"))
    summary = to_json_safe({
        "source": source, "mission": missions[0], "partial": any(r.truncated for r in records),
        "rows": rows, "closed_by": closers, "reduction_pct": comparable_reduction(rows, notes, withheld=withheld),
        "reduction_withheld": withheld,
        "runs": {run.label: {
            "log": str(record.path), "controller": record.run.get("controller"), "mission": mission,
            "truncated": record.truncated, "truncation": coverage.truncation, "log_span_s": list(coverage.span_s),
            "landing_reached": coverage.landing_reached,
            "steps_reached": [{"index": index, "name": name, "t_s": t} for index, name, t in coverage.steps],
            "events": [{"kind": kind, "t_s": t} for kind, t in coverage.events],
            "grasp_t_s": run.grasp_t_s, "tracked_window_s": list(window) if window is not None else None,
            "caveat": notes.get(run.label)}
            for run, record, coverage, window, mission in zip(runs, records, coverages, windows, missions)},
        "table_file": str(table_path), "figures": [str(p) for p in figures]})
    summary_path = out / "report.json"
    summary_path.write_text(dumps_json_safe(summary, indent=2), encoding="utf-8")
    notice = "".join(coverage_notice(run.label, record.path, coverage) for run, record, coverage in zip(runs, records, coverages))
    return Report(rms=rows, table=table, notice=notice, summary=summary, figures=tuple(figures),
                  table_path=table_path, summary_path=summary_path)


def report_from_log(path: str | Path, out_dir: str | Path, source: str = "estimate") -> Report:
    return report_from_logs([path], out_dir, source=source)
