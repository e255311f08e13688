"""`lidarpilot replay` of a flight record v2 (MCAP), and `--rebin`: observations rebuilt from the raw samples.

`replay_file(path, policy, rebin=...)` chooses the record's format by its first bytes, never its name: the
MCAP magic is a v2 record (read here), anything else goes to the JSON-lines reader (v1, runtime/record.py
`replay`); a file whose first byte cannot begin either is refused as not a flight record.

Plain replay feeds each recorded observation (its exact float32 values) to the model, as v1 does: the model's
observation spec must be the recorded one. With `rebin`, each observation is built again from the
revolution's raw samples, the recorded pose and goal, with the MODEL's contract (runtime/observation.py
build_observation), so a model with another contract (other bins, field of view, ranges, mount) can be run
on an old record:
- the model's observation spec equals the recorded one: each rebuilt observation must be bit-identical to
  the recorded one (the proof that the raw samples are all there) and the decisions are compared as in a
  plain replay (action, Q-values within the tolerances);
- another spec: the Q-values mean something else, so only the choice is compared: the share of decisions
  where the model's action equals the recorded one (its command, when the action tables differ) is the
  `agreement`, the first differences are listed.
A v1 record holds no raw samples: `rebin` on it is a RecordError. A record cut short (a killed daemon)
replays to its last complete decision, and the result carries a warning that says where it was cut.
See docs/replay.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from runtime.contract import ObservationSpec, PolicyContract
from runtime.files import InputFileError, open_regular
from runtime.flight.mcap_reader import open_record
from runtime.flight.mcap_writer import MAGIC
from runtime.flight.samples import RecordedStep, decisions, record_contract, revolutions
from runtime.observation import build_observation
from runtime.record import MAX_KEPT_DIFFERENCES, RecordedDecision, RecordError, ReplayResult, _difference, replay

__all__ = ["replay_file", "replay_mcap", "record_format", "McapReplayResult", "contract_differences"]

_JSON_STARTS = frozenset(b' \t\r\n{["-0123456789tfn')
"""Bytes a JSON-lines file can begin with (its header line is a JSON value; whitespace before it)."""


def record_format(path: str | Path) -> str:
    """"mcap" or "jsonl", by the file's first bytes; RecordError if it can be neither (or cannot be read)."""
    try:
        with open_regular(path) as f:
            head = f.read(len(MAGIC))
    except InputFileError as e:
        raise RecordError(f"record {path}: {e}") from None
    except OSError as e:
        raise RecordError(f"record {path}: cannot read: {e.strerror or e}") from None
    if head == MAGIC:
        return "mcap"
    if head and head[0] not in _JSON_STARTS:
        what = "begins like MCAP but its magic is cut short" if MAGIC.startswith(head) else \
            f"begins with byte {head[0]:#04x}"
        raise RecordError(f"record {path}: line 1: neither an MCAP flight record nor a JSON-lines one (it {what}): "
                          "not a flight record")
    return "jsonl"


@dataclass
class McapReplayResult(ReplayResult):
    """ReplayResult (runtime/record.py) plus what an MCAP replay adds: the cut, and --rebin's figures."""

    rebin: bool = False
    same_observation: bool = True
    """The model's observation spec is the recorded one (with rebin: observations must be bit-identical)."""
    observations_differing: int = 0
    """With rebin and the same spec: decisions whose rebuilt observation is not bit-identical to the recorded."""
    compared_q: bool = True
    """Q-values compared (within the tolerances): the same observation spec and action table, else only the choice."""
    agreeing: int = 0
    """Decisions whose action (or, across action tables, command) equals the recorded one."""
    contract_differences: list[str] = field(default_factory=list)
    cut: dict[str, Any] | None = None
    """{"offset", "reason"} of a record cut short, else None."""

    @property
    def agreement(self) -> float | None:
        return None if not self.decisions else self.agreeing / self.decisions

    def to_dict(self, limit: int = 20) -> dict[str, Any]:
        out = super().to_dict(limit)
        out.update(format="mcap", rebin=self.rebin, agreement=self.agreement, agreeing=self.agreeing, cut=self.cut)
        if self.rebin:
            out.update(same_observation=self.same_observation, contract_differences=self.contract_differences,
                       observations_differing=self.observations_differing if self.same_observation else None)
        if not self.compared_q:  # Q-values of another contract's model are not compared
            out["max_abs_q_diff"] = None
        return out

    def summary(self) -> str:
        if not self.rebin:
            if self.compared_q:
                return super().summary()
            return (f"{self.decisions} decisions replayed with the model's action table "
                    f"({'; '.join(self.contract_differences)}): {self._agreement_text()}, {self.n_differing} differ")
        return self._rebin_summary()

    def _agreement_text(self) -> str:
        share = "n/a" if self.agreement is None else f"{100 * self.agreement:.1f}%"
        return f"agreement with the recorded actions {share} ({self.agreeing} of {self.decisions})"

    def _rebin_summary(self) -> str:
        agreement = self._agreement_text()
        if self.same_observation:
            text = (f"{self.decisions} decisions re-binned from the raw samples with the recorded observation spec: "
                    f"{self.decisions - self.observations_differing} observations bit-identical to the recorded, ")
            if self.compared_q:
                return text + f"{self.n_differing} decisions differ (max |dq| {self.max_abs_q_diff:.3g})"
            return text + f"{agreement} ({'; '.join(self.contract_differences)}), {self.n_differing} differ"
        return (f"{self.decisions} decisions re-binned from the raw samples with the model's contract "
                f"({'; '.join(self.contract_differences)}): {agreement}, {self.n_differing} differ")


def contract_differences(recorded: PolicyContract, model: PolicyContract) -> list[str]:
    """What differs between the recorded contract's observation spec, decision window and action table and the
    model's, one 'name recorded -> model' item each."""
    out = []
    for name in ObservationSpec.__dataclass_fields__:
        a, b = getattr(recorded.observation, name), getattr(model.observation, name)
        if a != b:
            out.append(f"{name} {a!r} -> {b!r}")
    if recorded.decision_window != model.decision_window:  # the record's revolutions were cut by its own rule
        out.append(f"decision_window {recorded.decision_window!r} -> {model.decision_window!r}")
    if recorded.actions != model.actions:
        out.append(f"actions {recorded.actions.n} -> {model.actions.n} "
                   f"({'other commands' if recorded.actions.n == model.actions.n else 'another table'})")
    return out


def replay_file(record_path: str | Path, policy, *, rebin: bool = False, atol: float = 1e-5,
                rtol: float = 1e-5) -> ReplayResult:
    """Replay a flight record of either format (see the module's docstring) through `policy`."""
    if record_format(record_path) == "jsonl":
        if rebin:
            raise RecordError(f"record {record_path}: a JSON-lines record (v1) holds the bins, not the raw samples: "
                              "--rebin needs an MCAP record (lidarpilot run --record FILE.mcap)")
        return replay(record_path, policy, atol=atol, rtol=rtol)
    return replay_mcap(record_path, policy, rebin=rebin, atol=atol, rtol=rtol)


def replay_mcap(record_path: str | Path, policy, *, rebin: bool = False, atol: float = 1e-5,
                rtol: float = 1e-5) -> McapReplayResult:
    """Re-run an MCAP record's decisions through `policy` (runtime.policy.Policy or alike), streaming it;
    with `rebin`, on observations rebuilt from the raw samples with the policy's contract."""
    from runtime.policy import NonFiniteOutput

    out = McapReplayResult(rebin=rebin)
    with open_record(record_path) as f:
        recorded = record_contract(f)
        model = policy.contract
        out.same_observation = recorded.observation == model.observation
        out.contract_differences = contract_differences(recorded, model)
        if not rebin and not out.same_observation:
            raise RecordError(
                f"record {record_path}: the model's observation spec differs from the recorded one "
                f"({'; '.join(out.contract_differences)}): its inputs would mean something else (--rebin builds "
                "them again from the raw samples with the model's contract)")
        same_actions = recorded.actions == model.actions
        out.compared_q = out.same_observation and same_actions
        steps = revolutions(f) if rebin else decisions(f)
        for step in steps:
            out.decisions += 1
            obs = step.obs
            obs_note = None
            if rebin:
                rev = step.revolution
                obs = build_observation(rev.angle_deg, rev.distance_mm, rev.quality, step.pose, step.goal_xy,
                                        model.observation)
                if out.same_observation and obs.tobytes() != step.obs.tobytes():
                    out.observations_differing += 1
                    obs_note = _obs_difference(step.obs, obs)
            try:
                action, q = policy.act(obs)
            except NonFiniteOutput:
                action, q = None, None
            diff = _judge(step, action, q, out, compare_q=out.compared_q,
                          same_actions=same_actions, model=model, recorded=recorded, atol=atol, rtol=rtol)
            if obs_note is not None:
                diff = diff or {"i": step.i, "recorded_action": step.action, "replayed_action": action}
                diff["observation"] = obs_note
            if diff is not None:
                out.n_differing += 1
                if len(out.differing) < MAX_KEPT_DIFFERENCES:
                    out.differing.append(diff)
        if f.truncated_at_offset is not None:
            out.cut = {"offset": f.truncated_at_offset, "reason": f.cut_reason}
            out.warnings.append(f"record {record_path}: cut at offset {f.truncated_at_offset} ({f.cut_reason}): "
                                f"replayed the {out.decisions} decisions before the cut")
    return out


def _judge(step: RecordedStep, action: int | None, q: np.ndarray | None, out: McapReplayResult, *,
           compare_q: bool, same_actions: bool, model: PolicyContract, recorded: PolicyContract, atol: float,
           rtol: float) -> dict[str, Any] | None:
    """The difference between a recorded decision and its replay, or None; counts agreement in `out`."""
    if same_actions:
        agrees = action == step.action
    else:  # another action table: the same choice is the same command
        agrees = (None if action is None else model.actions.command(action)) == \
            (None if step.action is None else recorded.actions.command(step.action))
    out.agreeing += agrees
    if compare_q:
        rec = RecordedDecision(step.index, step.i, step.obs, step.action, step.q, step.decision)
        return _difference(rec, action, q, out, atol=atol, rtol=rtol)
    if agrees:
        return None
    diff = {"i": step.i, "recorded_action": step.action, "replayed_action": action, "recorded_q": step.decision["q"]}
    if q is not None:
        diff["replayed_q"] = [float(v) for v in q]
    return diff


def _obs_difference(recorded: np.ndarray, rebuilt: np.ndarray) -> str:
    differ = np.flatnonzero(recorded.view(np.uint32) != rebuilt.view(np.uint32))
    k = int(differ[0])
    return (f"the rebuilt observation differs from the recorded one in {differ.size} of {recorded.size} values "
            f"(first: [{k}] {float(recorded[k])!r} recorded, {float(rebuilt[k])!r} rebuilt)")
