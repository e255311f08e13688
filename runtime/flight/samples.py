"""The decisions and raw revolutions of a flight record v2 (MCAP), decoded and checked.

`revolutions(record)` pairs each `/lidar/points` message (the revolution's raw samples, exactly as the daemon
had them: runtime/flight/channels.py `points_to_samples`) with the `/policy/decision` message of the same
decision, and yields one `RecordedRevolution` per decision: the `runtime.lidar.revolution.Revolution`, the
device's start flags, the odometry pose and goal the observation was built with, the observation the network
saw (its exact float32 values), the action, Q-values and commands, and the record's contract. It is what
`lidarpilot replay --rebin` rebuilds observations from and what `lidarpilot calibrate` fits a lidar model to.
`decisions(record)` reads the decisions only (no samples: what a plain replay needs).

Pairing: the recorder writes a decision's messages together, the points first and the decision last, with
the same log time; a chunk boundary may fall between them, so a points message waits for its decision.
A record cut short (a killed daemon) may end between the two: that last revolution is not yielded (its
decision is not in the file). Anything else out of place - a decision without points, two points messages
in a row, a decision whose `n_samples` is not its points' count - is a RecordError.

Errors are runtime/record.py's RecordError, one line naming the file and the message:
"record FILE: /policy/decision message 12 (i=11): 'q' must be a list of 5 numbers, got ...". Streaming:
one chunk of the file in memory at a time (runtime/flight/mcap_reader.py), whatever the record's length.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.contract import ContractError, PolicyContract
from runtime.flight.channels import T_DECISION, T_POINTS, ChannelDecodeError, decision_obs, points_to_samples
from runtime.flight.mcap_reader import McapMessage, RecordFile, open_record
from runtime.lidar.revolution import Revolution
from runtime.record import _F32_MAX, FORMAT, RecordError, _is_int, _json_kind, _short

__all__ = ["RecordedRevolution", "RecordedStep", "revolutions", "decisions", "record_contract", "opened"]

RECORD_VERSION = 2


@dataclass(frozen=True)
class RecordedStep:
    """One decision of an MCAP record, checked: what the network saw and chose.

    obs: float32[obs_size] exactly as the network saw it (the bins, then the goal features).
    pose: odometry (x_m, y_m, theta_rad; robot frame x forward, y left, counter-clockwise), as the daemon had it.
    goal_xy: the goal in the odometry frame (m). action / q: None when the network's output was not finite.
    proposed: the action's (v_m_s, omega_rad_s) before the supervisor (None as action); command: what was sent.
    decision: the message's JSON, as recorded (replay lists its `q` beside the replayed one).
    """

    index: int
    """Position among the record's /policy/decision messages (0 = the first)."""
    i: int
    seq: int
    generation: int
    t_s: float
    """The revolution's completion time (the daemon's monotonic clock)."""
    log_time_ns: int
    obs: np.ndarray
    pose: tuple[float, float, float]
    goal_xy: tuple[float, float]
    action: int | None
    q: np.ndarray | None
    proposed: tuple[float, float] | None
    command: tuple[float, float]
    stop: str | None
    latency_ms: float | None
    decision: dict[str, Any]


@dataclass(frozen=True)
class RecordedRevolution(RecordedStep):
    """A decision with the raw revolution it was made on (see the module's docstring).

    revolution: angle_deg (RPLidar: clockwise degrees from the device's forward mark), distance_mm (0 = no
        return), quality, t_s (monotonic arrival time of each sample), t_complete_s (= t_s of the decision).
    new_scan: per sample, the device's start flag (bool).
    contract: the record's contract (the observation was built with its `observation` spec).
    """

    revolution: Revolution
    new_scan: np.ndarray
    contract: PolicyContract


def record_contract(record: RecordFile) -> PolicyContract:
    """The contract in a record's header (the one the recorded observations were built with)."""
    header = record.header
    if header.get("format") != FORMAT:
        raise RecordError(f"record {record.path}: not a lidarpilot flight record header "
                          f"(format={header.get('format')!r})")
    if header.get("version") != RECORD_VERSION:
        raise RecordError(f"record {record.path}: record version {header.get('version')!r}, an MCAP record is "
                          f"version {RECORD_VERSION}")
    try:
        return PolicyContract.from_metadata(header.get("contract", {}))
    except ContractError as e:
        raise RecordError(f"record {record.path}: contract in the header: {e}") from None


@contextmanager
def opened(record: RecordFile | str | Path) -> Iterator[RecordFile]:
    """The record itself, or the file at a path opened (and closed after)."""
    if isinstance(record, RecordFile):
        yield record
        return
    with open_record(record) as f:
        yield f


def decisions(record: RecordFile | str | Path) -> Iterator[RecordedStep]:
    """Every decision of an MCAP record, in order, checked against the record's contract. A record cut short
    ends at its last complete decision (then `record.truncated_at_offset` and `cut_reason` say where)."""
    with opened(record) as f:
        parse = _DecisionParser(f, record_contract(f))
        for msg in f.messages([T_DECISION]):
            yield parse(msg)


def revolutions(record: RecordFile | str | Path) -> Iterator[RecordedRevolution]:
    """Every decision of an MCAP record with its raw revolution, in order (see the module's docstring).

    `record`: an open RecordFile (runtime/flight/mcap_reader.py `open_record`) or a path. A cut record ends
    at its last decision whose points and decision are both in the file. RecordError on anything malformed.
    """
    with opened(record) as f:
        contract = record_contract(f)
        parse = _DecisionParser(f, contract)
        pending: tuple[int, McapMessage] | None = None
        n_points = 0
        for msg in f.messages([T_POINTS, T_DECISION]):
            if msg.topic == T_POINTS:
                if pending is not None:
                    raise RecordError(f"record {f.path}: {T_POINTS} message {pending[0]} has no {T_DECISION} "
                                      "message after it (another points message follows)")
                pending = (n_points, msg)
                n_points += 1
                continue
            step = parse(msg)
            if pending is None:
                raise RecordError(f"record {f.path}: {parse.where(step.index, step.i)}: no {T_POINTS} message "
                                  "before it: the raw samples are missing")
            k, points = pending
            pending = None
            if points.log_time_ns != step.log_time_ns:
                raise RecordError(f"record {f.path}: {parse.where(step.index, step.i)}: log time "
                                  f"{step.log_time_ns}, the {T_POINTS} message before it {points.log_time_ns}: "
                                  "not the same decision")
            yield _with_samples(step, _samples(f, k, points, step, parse), contract)


def _samples(f: RecordFile, k: int, msg: McapMessage, step: RecordedStep, parse: _DecisionParser) -> tuple:
    where = f"record {f.path}: {T_POINTS} message {k}"
    try:
        angle, dist, quality, new_scan, t = points_to_samples(msg.json())
    except ChannelDecodeError as e:
        raise RecordError(f"{where}: {e}") from None
    except ValueError:
        raise RecordError(f"{where}: not JSON") from None
    n = step.decision.get("n_samples")
    if n != len(angle):
        raise RecordError(f"{where}: {len(angle)} samples, its decision ({parse.where(step.index, step.i)}) says "
                          f"n_samples {n!r}")
    return angle, dist, quality, new_scan, t


def _with_samples(step: RecordedStep, samples: tuple, contract: PolicyContract) -> RecordedRevolution:
    angle, dist, quality, new_scan, t = samples
    rev = Revolution(angle_deg=angle, distance_mm=dist, quality=quality, t_s=t, t_complete_s=step.t_s)
    fields = {k: getattr(step, k) for k in RecordedStep.__dataclass_fields__}
    return RecordedRevolution(**fields, revolution=rev, new_scan=new_scan, contract=contract)


class _DecisionParser:
    """Checks /policy/decision messages against the record's contract (one RecordError line per problem)."""

    def __init__(self, f: RecordFile, contract: PolicyContract):
        self.path, self.contract = f.path, contract
        self.n = 0

    def where(self, index: int, i: Any = None) -> str:
        return f"{T_DECISION} message {index}" + (f" (i={i})" if isinstance(i, int) else "")

    def __call__(self, msg: McapMessage) -> RecordedStep:
        index = self.n
        self.n += 1
        try:
            d = msg.json()
        except ValueError:
            raise self._error(index, None, "not JSON") from None
        if not isinstance(d, dict):
            raise self._error(index, None, f"a decision must be a JSON object, got {_json_kind(d)}")
        i = d.get("i")
        try:
            return self._step(index, msg, d)
        except _FieldError as e:
            raise self._error(index, i, str(e)) from None

    def _error(self, index: int, i: Any, text: str) -> RecordError:
        return RecordError(f"record {self.path}: {self.where(index, i)}: {text}")

    def _step(self, index: int, msg: McapMessage, d: dict[str, Any]) -> RecordedStep:
        n_actions = self.contract.actions.n
        spec = self.contract.observation
        for key in ("i", "seq", "generation", "t_s", "n_samples", "n_bins", "bins", "goal_features", "goal_xy",
                    "pose", "action", "q", "proposed", "command", "stop", "latency_ms"):
            if key not in d:
                raise _FieldError(f"the decision has no {key!r}")
        i = _integer(d, "i")
        if d["n_bins"] != spec.n_bins:
            raise _FieldError(f"'n_bins' is {_short(d['n_bins'])}, the recorded contract's is {spec.n_bins}")
        try:
            obs = decision_obs(d)
        except ChannelDecodeError as e:
            raise _FieldError(str(e)) from None
        if obs.shape[0] != spec.obs_size:
            raise _FieldError(f"'goal_features' must be a list of 2 numbers, got {_short(d['goal_features'])}")
        action = d["action"]
        if action is not None and not (_is_int(action) and 0 <= action < n_actions):
            raise _FieldError(f"'action' must be null or an action index, 0 to {n_actions - 1}, got {_short(action)}")
        q = None if d["q"] is None else _numbers(d["q"], n_actions, "q", float32=True)
        proposed = None if d["proposed"] is None else tuple(_numbers(d["proposed"], 2, "proposed"))
        stop = d["stop"]
        if stop is not None and not isinstance(stop, str):
            raise _FieldError(f"'stop' must be null or a reason, got {_short(stop)}")
        latency = None if d["latency_ms"] is None else _number(d["latency_ms"], "latency_ms")
        return RecordedStep(
            index=index, i=i, seq=_integer(d, "seq"), generation=_integer(d, "generation"),
            t_s=_number(d["t_s"], "t_s"), log_time_ns=msg.log_time_ns, obs=obs,
            pose=tuple(float(v) for v in _numbers(d["pose"], 3, "pose")),
            goal_xy=tuple(float(v) for v in _numbers(d["goal_xy"], 2, "goal_xy")),
            action=action, q=q, proposed=proposed,
            command=tuple(float(v) for v in _numbers(d["command"], 2, "command")),
            stop=stop, latency_ms=latency, decision=d)


class _FieldError(ValueError):
    pass


def _integer(d: dict[str, Any], key: str) -> int:
    v = d[key]
    if not _is_int(v) or v < 0:
        raise _FieldError(f"{key!r} must be an integer >= 0, got {_short(v)}")
    return v


def _number(v: Any, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _FieldError(f"{key!r} must be a number, got {_short(v)}")
    try:
        return float(v)
    except OverflowError:  # an integer beyond a double
        raise _FieldError(f"{key!r} must be a number within a double's range, got {_short(v)}") from None


def _numbers(value: Any, n: int, key: str, *, float32: bool = False) -> np.ndarray:
    """A list of n numbers (float32 values when `float32`: NaN and inf allowed, finite ones in float32's range)."""
    if not isinstance(value, list) or len(value) != n:
        raise _FieldError(f"{key!r} must be a list of {n} numbers, got {_short(value)}")
    out = np.array([_number(v, f"{key}[{k}]") for k, v in enumerate(value)], dtype=np.float64)
    if float32:
        big = np.flatnonzero(np.isfinite(out) & (np.abs(out) > _F32_MAX))
        if big.size:
            raise _FieldError(f"'{key}[{big[0]}]' must be a float32 number, got {_short(value[big[0]])}")
        return out.astype(np.float32)
    return out
