"""``aerograsp sweep``: how often each controller grasps, over many randomized trials.

Trial k of a sweep of seed S flies the mission on the simulator under the conditions its own seed
draws (``sim/trials.py``: the true vehicle, where the object lies and what it weighs, draught and
gusts, mocap latency and dropouts), through the same flight session that ``aerograsp run`` flies,
without a log. ``aerograsp run MISSION --trial SEED`` flies the same trial alone, with its log and
figures, and gives the same result.

A trial **succeeds** when the mission completed, the object was really held (the simulator's
truth, not the band switch), and it was released over the mission's ``[tray]``: its landing
point lies inside the tray's outline (a mission without a tray: released at all). Anything else
is a failure of one kind (:class:`TrialFailure`).

Engines: ``processes`` flies chunks of trials on local worker processes; ``dask`` sends the same
chunks to a Dask cluster as tasks — a local one on loopback, or the one ``--dask ADDRESS`` names.
Each trial depends on its seed alone and the results are put back in trial order, so every
engine and every number of workers gives the same per-trial results.

Per controller the summary gives the success rate with its Wilson 95 % interval, the failure
kinds with their counts, and the median and 95th percentile of each RMS column over its
successful trials.

Nothing flown is lost: each finished chunk of trials is appended to the sweep directory's
journal (``trials.jsonl``, :class:`SweepJournal`) and synced. The same command run again on the
same directory flies only the trials the journal lacks — after Ctrl-C, a crash, or with a larger
``--trials`` or another controller (trial k is the same flight whatever the sweep's size) — and
gives the same ``sweep.json`` as one uninterrupted sweep. A journal of another sweep (another
mission, seed, truth, software version or flight code, or a controller's vehicle or gains) is
refused.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import enum
import functools
import hashlib
import importlib.util
import json
import logging
import math
import multiprocessing
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Mapping, Sequence

import numpy as np

from companion.app.outputs import directory_named
from companion.config import VehicleConfig
from companion.core.flight_core import OutcomeKind
from companion.core.metrics import DOF_KEYS
from companion import __version__
from companion.errors import ConfigError, field_error
from companion.runtime.flightlog import dumps_json_safe, to_json_safe
from companion.runtime.session import FlightSession
from missions import Mission

WILSON_Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile
CHUNKS_PER_WORKER = 64  # many small chunks per worker keep the progress bar moving and every worker busy to the end
MAX_TRIALS = 100_000
# the batched engine's largest batch: the world's cost per trial falls with its size (benchmarks/
# world_speed.py), and a chunk is what a Ctrl-C loses and the journal keeps at once
BATCH_TRIALS_MAX = 200
WORKERS_PER_CORE_MAX = 4  # more local workers than this per core only queue for the CPU and fill the memory
DASK_SCHEME = "tcp://"
DASK_CONNECT_TIMEOUT_S = 10.0  # ASM: a scheduler on the lab network answers well within this
SWEEP_FILE = "sweep.json"
JOURNAL_FILE = "trials.jsonl"
JOURNAL_FORMAT = "aerograsp sweep journal 1"
FLIGHT_PACKAGES = ("companion", "sim", "missions")  # what a simulated trial runs
TABLE_FILE = "sweep_table.txt"


class TrialFailure(enum.Enum):
    """Why a trial did not succeed (the JSON's ``failures`` keys; a failsafe landing adds its fault)."""

    FAILSAFE_LAND = "failsafe_land"  # the first four (and TAKEOVER) are the flight's OutcomeKind
    AUTOPILOT_DISARMED = "autopilot_disarmed"
    LANDED_EARLY = "landed_early"
    GRASP_TIMEOUT = "grasp_timeout"
    TAKEOVER = "takeover"
    NOT_HELD = "not_held"  # the band closed without the object
    DROPPED = "dropped"  # held, then the payload broke away in flight
    NOT_RELEASED = "not_released"  # still held (or nowhere to be found) when the flight ended
    MISSED_TRAY = "missed_tray"  # released, landed outside the tray
    ERROR = "error"  # the trial could not fly (its message is in the trial's ``error``)


def failure_key(failure: TrialFailure, fault: str | None) -> str:
    """The ``failures`` key: the kind, and a failsafe landing's fault (``failsafe_land:pose_lost``)."""
    if failure is TrialFailure.FAILSAFE_LAND and fault:
        return f"{failure.value}:{fault.replace(' ', '_')}"
    return failure.value


def classify(outcome_kind: str, grasp: Mapping, mission) -> TrialFailure | None:
    """A finished trial's failure, None for a success (see the module docstring)."""
    kind = OutcomeKind(outcome_kind)
    if kind is not OutcomeKind.COMPLETED:
        return TrialFailure(kind.value)  # every other outcome kind is a failure kind of that name
    if not mission.expects_grasp:
        return None
    if not grasp.get("held"):
        return TrialFailure.NOT_HELD
    if grasp.get("broke_away"):
        return TrialFailure.DROPPED
    landed = grasp.get("object_landed_enu_m")
    if grasp.get("released_t_s") is None or landed is None:
        return TrialFailure.NOT_RELEASED
    if mission.tray is not None and not mission.tray.holds(landed):
        return TrialFailure.MISSED_TRAY
    return None


def trial_seed(sweep_seed: int, index: int) -> int:
    """Trial ``index``'s own seed in the sweep of ``sweep_seed``: the same whatever the sweep's size."""
    for name, value in (("--seed", sweep_seed), ("trial index", index)):
        if value < 0:
            raise field_error(name, value, "must be an integer ≥ 0")
    return int(np.random.SeedSequence([int(sweep_seed), int(index)]).generate_state(1, np.uint32)[0])


def wilson95(successes: int, trials: int) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion at 95 %."""
    if trials <= 0:
        return (math.nan, math.nan)
    z2, p = WILSON_Z95 ** 2, successes / trials
    centre = (p + z2 / (2 * trials)) / (1 + z2 / trials)
    half = WILSON_Z95 * math.sqrt(p * (1 - p) / trials + z2 / (4 * trials * trials)) / (1 + z2 / trials)
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass(frozen=True)
class SweepPlan:
    """What to fly: everything a worker needs to fly any trial of the sweep. It carries the
    vehicle and the mission themselves (they pickle), so a worker on another machine needs the
    same aerograsp version and no files."""

    cfg: VehicleConfig
    mission: Mission
    controllers: tuple[str, ...]
    trials: int
    seed: int
    truth: str = "randomized"
    # a controller flown with a gain set of its own (``--gains``): its vehicle; the others fly ``cfg``
    controller_vehicles: tuple[tuple[str, VehicleConfig], ...] = ()

    def __post_init__(self) -> None:
        if not 1 <= self.trials <= MAX_TRIALS:
            raise field_error("--trials", self.trials, f"must be an integer within [1, {MAX_TRIALS}]")

    def vehicle_for(self, controller: str) -> VehicleConfig:
        return dict(self.controller_vehicles).get(controller, self.cfg)


def trial_record(*, controller: str, index: int, seed: int, outcome: str, outcome_kind: str | None,
                 outcome_fault: str | None, grasp: Mapping, rms: Mapping[str, float], sim_time_s: float,
                 truth: Mapping, mission, saturated_fraction: float = math.nan, error: str | None = None) -> dict:
    """One trial's result as the sweep's JSON keeps it (``error``: why it could not fly; its
    ``outcome_kind`` is then None)."""
    failure = TrialFailure.ERROR if error is not None else classify(outcome_kind, grasp, mission)
    landed = grasp.get("object_landed_enu_m")
    extra = {"error": error} if error is not None else {}
    return {"controller": controller, "index": index, "seed": seed, "outcome": outcome, "outcome_kind": outcome_kind,
            "held": bool(grasp.get("held")), "in_tray": bool(landed is not None and mission.tray is not None
                                                             and mission.tray.holds(landed)),
            "success": failure is None, "failure": None if failure is None else failure_key(failure, outcome_fault),
            "grasp_t_s": grasp.get("t_s"), "released_t_s": grasp.get("released_t_s"), "object_landed_enu_m": landed,
            "sim_time_s": sim_time_s, "saturated_fraction": saturated_fraction, "rms": {key: float(rms.get(key, math.nan)) for key in DOF_KEYS}, "truth": dict(truth),
            **extra}


def fly_trial(plan: SweepPlan, controller: str, index: int) -> dict:
    """Trial ``index`` of ``plan`` for ``controller``, flown to the end in lockstep."""
    from companion.app.wiring import trial_backend, trial_conditions

    cfg, mission = plan.vehicle_for(controller), plan.mission
    conditions = trial_conditions(cfg, mission, trial_seed(plan.seed, index), plan.truth)
    try:
        backend = trial_backend(cfg, mission, conditions)
        result = asyncio.run(FlightSession(cfg, mission, backend.ports, controller=controller).run())
    except Exception as exc:  # a trial that cannot fly is counted with its error, and the sweep goes on
        return _flown(plan, controller, index, conditions, exc, None)
    return _flown(plan, controller, index, conditions, result, backend)


def fly_chunk(plan: SweepPlan, controller: str, indices: Sequence[int]) -> list[dict]:
    """A worker's task: several trials, one after another."""
    return [fly_trial(plan, controller, index) for index in indices]


def fly_batch(plan: SweepPlan, controller: str, indices: Sequence[int]) -> list[dict]:
    """A worker's task on the batched engine: several trials side by side, in one world of a
    batch, each flown by its own session on one event loop (``wiring.trial_batch``). A trial's
    own error ends that trial only; one the shared world raises (no trial can fly on in it) has
    every trial of the chunk flown alone instead, each to its own result or error."""
    from companion.app.wiring import trial_batch, trial_conditions

    cfg, mission = plan.vehicle_for(controller), plan.mission
    conditions = [trial_conditions(cfg, mission, trial_seed(plan.seed, index), plan.truth) for index in indices]
    try:
        batch = trial_batch(cfg, mission, conditions)
    except Exception as exc:
        return [_flown(plan, controller, index, cond, exc, None) for index, cond in zip(indices, conditions)]

    async def fly(trial: int, backend):
        try:
            return await FlightSession(cfg, mission, backend.ports, controller=controller).run()
        except Exception as exc:  # this trial's error; the others fly on
            return exc
        finally:
            batch.lockstep.finished(trial)

    async def side_by_side():
        return await asyncio.gather(*(fly(k, backend) for k, backend in enumerate(batch.backends)))

    results = asyncio.run(side_by_side())
    if batch.lockstep.failure is not None:  # the shared world broke down: each trial flies alone, as on `processes`
        return fly_chunk(plan, controller, indices)
    return [_flown(plan, controller, index, cond, result, backend)
            for index, cond, result, backend in zip(indices, conditions, results, batch.backends)]


def _flown(plan: SweepPlan, controller: str, index: int, conditions, result, backend) -> dict:
    """The record of a trial flown to ``result`` (a ``RunResult``, or the exception it failed with)."""
    cfg, mission = plan.vehicle_for(controller), plan.mission
    truth = conditions.summary(cfg)
    if isinstance(result, Exception):
        return trial_record(controller=controller, index=index, seed=conditions.seed, outcome=f"error: {result}",
                            outcome_kind=None, outcome_fault=None, grasp={}, rms={}, sim_time_s=math.nan, truth=truth,
                            mission=mission, error=f"{type(result).__name__}: {result}")
    return trial_record(controller=controller, index=index, seed=conditions.seed, outcome=result.outcome,
                        outcome_kind=result.outcome_kind, outcome_fault=result.outcome_fault,
                        grasp={**result.grasp, **backend.grasp_truth()}, rms=result.rms, sim_time_s=result.sim_time_s,
                        truth=truth, mission=mission, saturated_fraction=result.saturated_fraction)


def chunks(indices: Sequence[int], workers: int) -> list[tuple[int, ...]]:
    """The trial indices, in their order, split into consecutive chunks, a few per worker."""
    return split(indices, min(len(indices), workers * CHUNKS_PER_WORKER))


def split(indices: Sequence[int], count: int) -> list[tuple[int, ...]]:
    """``indices``, in their order, in ``count`` (at least one) consecutive chunks of near equal size."""
    indices = tuple(indices)
    bounds = np.linspace(0, len(indices), max(1, count) + 1).round().astype(int)
    return [indices[a:b] for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def contents_sha(*objects) -> str:
    """A short digest of what ``objects`` hold (configs, missions: dataclasses as JSON)."""
    return hashlib.sha256(dumps_json_safe(list(objects)).encode()).hexdigest()[:16]


@functools.cache
def flight_code_sha() -> str:
    """A short digest of the code a trial flies (the companion, the simulator, the missions), so
    that trials flown before an edit of a working copy are never mixed with trials flown after
    it: a version number names a release, not a working copy."""
    digest = hashlib.sha256()
    for name in FLIGHT_PACKAGES:  # found, not imported: the simulator is the composition root's to import
        package = Path(next(iter(importlib.util.find_spec(name).submodule_search_locations)))
        for path in sorted(p for p in package.rglob("*.py") if p.is_file()):  # not an editor's lock link
            try:
                text = path.read_bytes()
            except OSError as exc:
                raise ConfigError(f"cannot read {path} to tell which flight code this is ({exc.strerror or exc})") from None
            name_bytes = path.relative_to(package.parent).as_posix().encode()
            digest.update(len(name_bytes).to_bytes(4, "little") + name_bytes + len(text).to_bytes(8, "little") + text)
    return digest.hexdigest()[:16]


def _journal_header(line: str) -> dict | None:
    """The first line of a journal as the sweep it names; None for a line that is no such header."""
    try:
        header = json.loads(line)
    except ValueError:
        return None
    return header if isinstance(header, dict) and header.get("format") == JOURNAL_FORMAT else None


class SweepJournal:
    """The trials a sweep directory has flown, one JSON line each after a first line naming the
    sweep they belong to; every line is synced as it is written. A last line cut short by a crash
    is dropped (its trials are flown again); any other damage is refused."""

    def __init__(self, directory: Path, plan: SweepPlan, flag: str | None = "--out"):
        """``flag``: the option that named ``directory`` (None: the default one), for messages."""
        self.path = Path(directory) / JOURNAL_FILE
        self._flag = directory_named(flag, directory)
        # the mission by what it says, not by the path it was read from
        mission = dataclasses.replace(plan.mission, source="")
        self._identity = {"format": JOURNAL_FORMAT, "mission": plan.mission.id, "mission_sha": contents_sha(mission),
                          "seed": plan.seed, "truth": plan.truth, "software_version": software_version(),
                          "flight_code_sha": flight_code_sha()}
        self._vehicles = {c: contents_sha(plan.vehicle_for(c)) for c in plan.controllers}
        self._done: dict[str, dict[int, dict]] = {}
        try:
            self._file = open(self.path, "r+b" if self.path.exists() else "w+b")
        except OSError as exc:
            raise ConfigError(f"{self._flag}: cannot open its journal {JOURNAL_FILE} ({exc.strerror or exc})") from None
        try:
            self._read()
        except BaseException:
            self._file.close()
            raise

    def _read(self) -> None:
        data = self._file.read()
        whole = data[:data.rfind(b"\n") + 1]  # a line without its newline was being written when the sweep stopped
        lines = whole.decode("utf-8", errors="replace").split("\n")[:-1]
        header_start = json.dumps({"format": JOURNAL_FORMAT})[:-1].encode()
        if not lines and not (header_start.startswith(data) or data.startswith(header_start)):
            raise self._not_a_journal()
        header = _journal_header(lines[0]) if lines else None
        if len(lines) <= 1 and (not lines or header is not None):  # no trial yet: start anew
            self._start()
            return
        if header is None:
            raise self._not_a_journal()
        changed = [f"{k} ({header.get(k)!r} there, {self._identity[k]!r} here)"
                   for k in self._identity if header.get(k) != self._identity[k]]
        if changed:
            raise ConfigError(f"{self._flag}: its trials were flown for another sweep (it differs in "
                              f"{', '.join(changed)}); {self._remedy}")
        for number, line in enumerate(lines[1:], start=2):
            try:
                entry = json.loads(line)
                controller, trial = str(entry["controller"]), dict(entry["trial"])
                index, _ = int(trial["index"]), bool(trial["success"])
            except (ValueError, KeyError, TypeError):
                raise ConfigError(f"{self._flag}: {JOURNAL_FILE} line {number} is damaged; delete that line "
                                  "to fly its trials again") from None
            if controller in self._vehicles and entry.get("vehicle_sha") != self._vehicles[controller]:
                raise ConfigError(f"{self._flag}: its {controller} trials were flown with another vehicle or gain "
                                  f"set (--vehicle, --gains); {self._remedy}")
            self._done.setdefault(controller, {})[index] = trial
        self._file.seek(len(whole))
        self._file.truncate()

    @property
    def _remedy(self) -> str:
        return f"pass --out DIR for this sweep, or move {self.path} away to fly every trial again"

    def _start(self) -> None:
        self._file.seek(0)
        self._file.truncate()
        self._write(self._identity)
        self._sync()
        try:  # the journal's name in its directory, against a power cut
            fd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError as exc:
            raise self._cannot_write(exc) from None

    def _not_a_journal(self) -> ConfigError:
        return ConfigError(f"{self._flag}: {JOURNAL_FILE} there is not an aerograsp sweep journal; "
                           "pass --out DIR for this sweep")

    def _cannot_write(self, exc: OSError) -> ConfigError:
        return ConfigError(f"{self._flag}: cannot write {JOURNAL_FILE} ({exc.strerror or exc}); the trials "
                           "already in it are kept: run the same command again")

    def _write(self, entry: dict) -> None:
        try:
            self._file.write(json.dumps(entry, default=to_json_safe).encode() + b"\n")
        except OSError as exc:
            raise self._cannot_write(exc) from None

    def _sync(self) -> None:
        try:
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError as exc:
            raise self._cannot_write(exc) from None

    def done(self, controller: str) -> dict[int, dict]:
        """The trials of ``controller`` already flown, by index."""
        return dict(self._done.get(controller, {}))

    def append(self, controller: str, records: Sequence[dict]) -> None:
        for record in records:
            self._write({"controller": controller, "vehicle_sha": self._vehicles[controller], "trial": record})
        self._sync()

    def close(self) -> None:
        with contextlib.suppress(OSError):  # a write that failed said so when it failed
            self._file.close()


# --- engines -------------------------------------------------------------------------------------

def _ignore_sigint() -> None:
    """A worker leaves Ctrl-C to the sweep, which stops the pool (a terminal sends SIGINT to all)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class ProcessEngine:
    """Chunks on ``workers`` local processes (spawned: each starts from a clean interpreter)."""

    name = "processes"
    task = staticmethod(fly_chunk)

    def __init__(self, workers: int):
        self.workers = workers
        self.address = None
        self._pool = multiprocessing.get_context("spawn").Pool(workers, initializer=_ignore_sigint)

    def chunks(self, indices: Sequence[int]) -> list[tuple[int, ...]]:
        return chunks(indices, self.workers)

    def run(self, plan: SweepPlan, controller: str, work: Sequence[Sequence[int]]) -> Iterator[list[dict]]:
        yield from self._pool.imap_unordered(functools.partial(self.task, plan, controller), work)

    def close(self, interrupted: bool = False) -> None:
        if interrupted:
            self._pool.terminate()  # trials under way are abandoned, not waited for
        else:
            self._pool.close()
        self._pool.join()


class BatchedEngine(ProcessEngine):
    """Chunks of up to ``BATCH_TRIALS_MAX`` trials, each flown side by side in one world of a
    batch (:func:`fly_batch`), on ``workers`` local processes."""

    name = "batched"
    task = staticmethod(fly_batch)

    def chunks(self, indices: Sequence[int]) -> list[tuple[int, ...]]:
        return split(indices, max(min(len(indices), self.workers), math.ceil(len(indices) / BATCH_TRIALS_MAX)))


class DaskEngine:
    """Chunks as tasks on a Dask cluster: the one at ``address``, or a local one of ``workers``
    single-threaded worker processes listening on loopback only."""

    name = "dask"

    def __init__(self, workers: int | None, address: str | None = None):
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise ConfigError("--engine dask: Dask is not installed (pip install 'aerograsp[dask]')") from None
        self._cluster = None
        logging.getLogger("distributed").setLevel(logging.WARNING)  # its start-up notices are not the sweep's
        if address is None:
            # loopback only, every port (the scheduler's web routes too) picked free by the system
            self._cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                         scheduler_port=0, dashboard_address="127.0.0.1:0",
                                         silence_logs=logging.WARNING)
            try:
                self._client = Client(self._cluster)
            except BaseException:
                self._cluster.close()
                raise
        else:
            try:
                self._client = Client(address, timeout=DASK_CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError) as exc:
                raise ConfigError(f"--dask = {address!r}: no Dask scheduler answered ({exc})") from None
            try:
                self._check_remote(address)
            except BaseException:
                self._client.close()
                raise
        self.workers = len(self._client.scheduler_info().get("workers", {}))
        self.address = self._client.scheduler.address

    def _check_remote(self, address: str) -> None:
        """A lab's cluster: some worker up within the timeout, each running this aerograsp."""
        try:
            self._client.wait_for_workers(1, timeout=DASK_CONNECT_TIMEOUT_S)
        except TimeoutError:
            raise ConfigError(f"--dask = {address!r}: the scheduler has no worker (start one with "
                              f"`dask worker {address}`)") from None
        try:
            versions = self._client.run(software_version)
        except Exception as exc:  # a worker that cannot import aerograsp
            raise ConfigError(f"--dask = {address!r}: a worker cannot run aerograsp ({type(exc).__name__}: {exc}); "
                              f"install aerograsp {__version__} on every worker") from None
        other = {worker: v for worker, v in versions.items() if v != __version__}
        if other:
            worker, version = next(iter(other.items()))
            raise ConfigError(f"--dask = {address!r}: worker {worker} runs aerograsp {version}, this is {__version__}; "
                              "every worker must run the same version")
        codes = self._client.run(flight_code_sha)
        edited = {worker: code for worker, code in codes.items() if code != flight_code_sha()}
        if edited:
            worker, code = next(iter(edited.items()))
            raise ConfigError(f"--dask = {address!r}: worker {worker} flies other code (flight code {code}, this "
                              f"computer's {flight_code_sha()}); every worker must run the same copy of aerograsp")

    def chunks(self, indices: Sequence[int]) -> list[tuple[int, ...]]:
        return chunks(indices, self.workers)

    def run(self, plan: SweepPlan, controller: str, work: Sequence[Sequence[int]]) -> Iterator[list[dict]]:
        from dask.distributed import as_completed

        futures = self._client.map(fly_chunk, [plan] * len(work), [controller] * len(work), list(work), pure=False)
        try:
            for future in as_completed(futures):
                yield future.result()
        finally:
            self._client.cancel([f for f in futures if not f.done()])

    def close(self, interrupted: bool = False) -> None:
        self._client.close()
        if self._cluster is not None:
            self._cluster.close()


def software_version() -> str:
    """This aerograsp's version (run on each Dask worker to check it matches)."""
    return __version__


def dask_address(flag: str, value: str) -> str:
    """A scheduler address as ``tcp://HOST:PORT`` (``HOST:PORT`` means tcp; TLS would need
    certificates, which the sweep has no flags for)."""
    text = value.strip()
    if not text.startswith(DASK_SCHEME):
        if "://" in text:
            raise field_error(flag, value, f"must be a Dask scheduler address, {DASK_SCHEME}HOST:PORT")
        text = DASK_SCHEME + text
    host, sep, port = text.split("://", 1)[1].rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise field_error(flag, value, "must be HOST:PORT with a port within [1, 65535], e.g. tcp://scheduler.example:8786")
    return text


ENGINES = {"batched": BatchedEngine, "processes": ProcessEngine, "dask": DaskEngine}


def open_engine(name: str, workers: int | None, address: str | None = None):
    """``workers`` local processes (None: this computer's cores); a Dask ``address``: its own."""
    if name not in ENGINES:
        raise field_error("--engine", name, f"must be one of {', '.join(ENGINES)}")
    if name in ("batched", "processes"):
        return ENGINES[name](workers or default_workers())
    return DaskEngine(workers or (default_workers() if address is None else None), address)


# --- the sweep -----------------------------------------------------------------------------------

def summarize_controller(records: Sequence[dict]) -> dict:
    """Success, its interval, failure counts, and the RMS medians and 95th percentiles of one
    controller over its successful trials (flights that carried the object all the way: a trial
    that failed part-way flew another flight, and its tracking errors do not compare)."""
    trials = len(records)
    success = sum(1 for r in records if r["success"])
    failures: dict[str, int] = {}
    for r in records:
        if r["failure"] is not None:
            failures[r["failure"]] = failures.get(r["failure"], 0) + 1
    rms = {}
    for key in DOF_KEYS:
        values = np.array([r["rms"][key] for r in records if r["success"]], dtype=float)
        values = values[np.isfinite(values)]
        rms[key] = {"median": float(np.median(values)) if values.size else math.nan,
                    "p95": float(np.percentile(values, 95)) if values.size else math.nan, "trials": int(values.size)}
    return {"trials": trials, "success": success, "success_rate": success / trials if trials else math.nan,
            "wilson95": list(wilson95(success, trials)), "failures": dict(sorted(failures.items())), "rms": rms}


Progress = Callable[[str, int, int, int], None]  # (controller, done, successes, trials)


def run_sweep(plan: SweepPlan, engine, progress: Progress | None = None, journal: SweepJournal | None = None) -> dict:
    """Fly every trial of ``plan`` on ``engine`` (with ``journal``: those it lacks, each chunk
    written to it as it lands); the sweep's JSON document."""
    mission = plan.mission
    wall0 = time.monotonic()
    everything: list[dict] = []
    controllers = {}
    resumed = 0
    for controller in plan.controllers:
        known = journal.done(controller) if journal is not None else {}
        records = [known[k] for k in range(plan.trials) if k in known]
        resumed += len(records)
        work = engine.chunks([k for k in range(plan.trials) if k not in known])
        if progress is not None:
            progress(controller, len(records), sum(r["success"] for r in records), plan.trials)
        for done in engine.run(plan, controller, work) if work else ():
            if journal is not None:
                journal.append(controller, done)
            records.extend(done)
            if progress is not None:
                progress(controller, len(records), sum(r["success"] for r in records), plan.trials)
        records.sort(key=lambda r: r["index"])
        controllers[controller] = summarize_controller(records)
        everything.extend(records)
    return {"mission": mission.id, "truth": plan.truth, "seed": plan.seed, "engine": engine.name,
            "workers": engine.workers, "dask_address": engine.address,
            "wall_time_s": time.monotonic() - wall0, "resumed_trials": resumed,
            "sim_time_s": float(np.nansum([r["sim_time_s"] for r in everything])),
            "trials_per_controller": plan.trials, "controllers": controllers, "trials": everything}


class SweepProgressBar:
    """One tqdm bar per controller over its trials, with the running success rate."""

    def __init__(self, stream=None):
        self._stream = stream or sys.stderr
        self._bars: dict[str, object] = {}

    def __call__(self, controller: str, done: int, successes: int, trials: int) -> None:
        from tqdm import tqdm

        bar = self._bars.get(controller)
        if bar is None:
            self.close()  # the previous controller's bar stays as it ended, one line above
            bar = self._bars[controller] = tqdm(total=trials, desc=f"{controller:>8s}", unit="trial", file=self._stream,
                                                mininterval=0.2, dynamic_ncols=False, leave=True)
        if done:
            bar.set_postfix_str(f"success {successes}/{done} ({100.0 * successes / done:.1f} %)", refresh=False)
        bar.update(done - bar.n)  # one redraw, with the new rate

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()  # a closed bar's close does nothing


def sweep_table(result: Mapping, paper: Mapping[str, Mapping[str, float]] | None = None) -> str:
    """The sweep's table for people: success with interval and failures, then RMS median / p95."""
    lines = [f"sweep {result['mission']} · {result['trials_per_controller']} trials per controller · truth "
             f"{result['truth']} · seed {result['seed']} · engine {result['engine']} ({result['workers']} workers)",
             f"{'controller':<12s}{'trials':>7s}{'success':>9s}{'rate':>9s}   Wilson 95 %"]
    for name, c in result["controllers"].items():
        lo, hi = c["wilson95"]
        lines.append(f"{name:<12s}{c['trials']:>7d}{c['success']:>9d}{100 * c['success_rate']:>8.1f} %"
                     f"   [{100 * lo:.1f}, {100 * hi:.1f}] %")
    for name, c in result["controllers"].items():
        failures = ", ".join(f"{kind} {n}" for kind, n in c["failures"].items()) or "none"
        lines.append(f"failures, {name}: {failures}")
    header = "".join(f"{key:>14s}" for key in DOF_KEYS)
    lines.append(f"RMS over the successful trials, median / p95:\n{'':<12s}{header}")
    for name, c in result["controllers"].items():
        cells = "".join(f"{_cell(c['rms'][key]['median'], key)}/{_cell(c['rms'][key]['p95'], key)}".rjust(14)
                        for key in DOF_KEYS)
        lines.append(f"{name:<12s}{cells}")
    for name, row in (paper or {}).items():
        lines.append(f"{'paper ' + name:<12s}" + "".join(f"{_cell(row[key], key):>14s}" for key in DOF_KEYS))
    return "\n".join(lines) + "\n"


def _cell(value: float, key: str) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:.3f}" if key.endswith("_m") else f"{value:.2f}"


def sweep_figures(result: Mapping, out_dir: Path, paper: Mapping[str, Mapping[str, float]] | None = None) -> list[Path]:
    """``success_rate.png`` (per controller, with the Wilson intervals) and ``rms_distributions.png``
    (each RMS column's spread over the trials, per controller, beside the paper's values)."""
    from matplotlib.figure import Figure

    from companion.app.report import save_png

    names = list(result["controllers"])
    fig = Figure(figsize=(1.6 + 1.2 * len(names), 3.6))
    ax = fig.add_subplot()
    rates = [100 * result["controllers"][n]["success_rate"] for n in names]
    lo = [rates[i] - 100 * result["controllers"][n]["wilson95"][0] for i, n in enumerate(names)]
    hi = [100 * result["controllers"][n]["wilson95"][1] - rates[i] for i, n in enumerate(names)]
    ax.bar(names, rates, color="#8fb3d9", yerr=[lo, hi], capsize=6)
    for i, n in enumerate(names):
        c = result["controllers"][n]
        ax.annotate(f"{c['success']}/{c['trials']}", (i, rates[i]), ha="center", va="bottom", fontsize=8,
                    xytext=(0, 3), textcoords="offset points")
    ax.set_ylim(0, 105)
    ax.set_ylabel("success, % (Wilson 95 %)")
    ax.set_title(f"{result['mission']}: {result['trials_per_controller']} trials, truth {result['truth']}", fontsize=9)
    paths = [save_png(fig, out_dir / "success_rate.png")]

    fig = Figure(figsize=(13, 6))
    axes = fig.subplots(2, 4).ravel()
    records = result["trials"]
    for ax, key in zip(axes, DOF_KEYS):
        data = [[r["rms"][key] for r in records if r["controller"] == n and r["success"]
                 and math.isfinite(r["rms"][key])] for n in names]
        shown = [i for i, d in enumerate(data) if d]
        if shown:
            ax.boxplot([data[i] for i in shown], positions=[i + 1 for i in shown], whis=(5, 95), showfliers=True,
                       flierprops={"markersize": 2})
        for k, (row_name, row) in enumerate((paper or {}).items()):
            ax.axhline(row[key], color=f"C{k + 1}", linestyle="--", linewidth=1, label=f"paper {row_name}")
        ax.set_xticks(range(1, len(names) + 1), names, fontsize=8)
        ax.set_title(key, fontsize=9)
    if paper:
        axes[0].legend(fontsize=7)
    fig.suptitle(f"{result['mission']}: RMS per successful trial (box: quartiles, whiskers 5–95 %)", fontsize=10)
    paths.append(save_png(fig, out_dir / "rms_distributions.png"))
    return paths


def default_workers() -> int:
    """This computer's cores (those this process may run on)."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def max_workers() -> int:
    return WORKERS_PER_CORE_MAX * default_workers()


@contextlib.contextmanager
def engine_for(name: str, workers: int | None, address: str | None):
    engine = open_engine(name, workers, address)
    try:
        yield engine
    except BaseException:
        engine.close(interrupted=True)
        raise
    engine.close()

