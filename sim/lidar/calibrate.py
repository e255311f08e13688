"""Fit the lidar model's parameters (sim/lidar/model.py) from one device's raw revolutions alone, no map.

`fit_revolutions(revs)` takes complete revolutions in arrival order, each with the arrays `angle_deg`,
`distance_mm`, `quality` and `t_s` (runtime.lidar.revolution.Revolution, a flight record's revolutions:
runtime/flight/samples.py), and returns a `Calibration`: every value with its standard error and the number of
revolutions used. `calibration_toml` writes it as a lidar profile (sim/lidar/calibrated.py reads it back);
`calibrate_command` is `lidarpilot calibrate RECORD --out FILE.toml`. docs/calibrate.md has the method, the
tolerances and what no record can tell without a map. In short:

- the encoder grid of each revolution: zero-distance samples sit on it (docs/rplidar.md), so a line through
  their angles against their index gives the revolution's start angle and encoder step;
- scan rate: the sample rate (samples over the time between the starts of revolutions half a record apart)
  times the mean encoder step / 360; its jitter: the spread of the per-revolution step (relative sd);
- the triangulation law: reported minus grid angle of every valid sample, fitted to
  -beam_angle + asin(beam_offset / distance) (the model's geometry, exact) by Gauss-Newton;
- dropouts against geometric zeros: a dropout is the device's (a Markov chain in time, independent from one
  revolution to the next), a geometric zero is the scene's (the same beam direction in the revolutions before
  and after, the robot's turn undone where its heading is known). Among the samples whose beam direction
  returned in both neighbouring revolutions the zero share is the dropout rate, and the chance that a zero
  follows two zeros gives the mean run length;
- the quality mix: the share of zeros with quality 0, the share of valid samples with quality 8-14.

Standard errors: the revolutions are cut into `blocks` consecutive blocks, every value is fitted on each, and
the standard error is the blocks' standard deviation over sqrt(blocks) (batch means: it holds whatever the
correlation within a revolution or between neighbouring ones).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from runtime.lidar.integrity import SHORT_RANGE_MM

__all__ = ["Calibration", "FitValue", "CalibrationError", "fit_revolutions", "calibration_toml",
           "calibrate_command", "encoder_grid", "LIDAR_KEYS", "PosedRevolution"]

MIN_ZEROS_FOR_GRID = 10
"""A revolution with fewer zero-distance samples has no grid of its own: it is left out of the fits that need
one (triangulation law, dropouts, jitter) and counted."""
GRID_RESIDUAL_DEG = 0.1
"""A zero more than this far off its revolution's grid line is not on the grid (refit without it)."""
MIN_REVOLUTIONS = 20
"""Fewer complete revolutions than this: no fit (the standard errors would mean nothing)."""
BEAM_LAW_MIN_MM = SHORT_RANGE_MM
"""The triangulation law is fitted on returns from this far: nearer, the offset physical A1 units report falls
from the geometry's value towards 0 (docs/rplidar.md; runtime/lidar/integrity.py SHORT_RANGE_MM)."""

LIDAR_KEYS = ("scan_rate_hz", "rate_jitter_rel", "dropout_rate", "dropout_run_samples", "zero_quality_share",
              "low_quality_share", "beam_offset_mm", "beam_angle_deg")
"""The fitted values written to [lidar]: LidarOptions field names, plus the beam geometry."""
FIT_KEYS = ("sample_rate_hz", "samples_per_revolution", "zero_share", "geometric_zero_share")
"""Fitted figures written to [fit] only: the sample rate is the scan mode's (the simulator takes it from the
profile), the rest follow from the values above and the scene."""


class CalibrationError(ValueError):
    """The revolutions cannot be fitted (too few, none with a grid): one line saying why."""


class RevolutionLike(Protocol):
    angle_deg: np.ndarray
    distance_mm: np.ndarray
    quality: np.ndarray
    t_s: np.ndarray


@dataclass(frozen=True)
class FitValue:
    value: float
    se: float
    """Standard error (batch means over the blocks); nan where a block had no estimate."""


@dataclass
class Calibration:
    base: str
    mode: str
    revolutions: int
    """Complete revolutions used."""
    values: dict[str, FitValue]
    """LIDAR_KEYS then FIT_KEYS."""
    rejected: int = 0
    """Revolutions left out (a sample count outside the profile's plausible range)."""
    without_grid: int = 0
    """Revolutions with too few zeros to find their encoder grid."""
    blocks: int = 0
    nominal_sample_rate_hz: float = math.nan
    source: str = ""
    notes: list[str] = field(default_factory=list)

    def table(self) -> str:
        """The fitted values, one a line, for a terminal."""
        lines = [f"calibrated {self.base} ({self.mode}) from {self.revolutions} revolutions"
                 f"{f' of {self.source}' if self.source else ''}; standard errors over {self.blocks} blocks"]
        for k, fv in self.values.items():
            lines.append(f"  {k:24s} {fv.value:12.6g}  +- {fv.se:.2g}")
        if math.isfinite(self.nominal_sample_rate_hz):
            lines.append(f"  ({self.mode}'s nominal sample rate {self.nominal_sample_rate_hz:g} Hz)")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


# -- the grid -----------------------------------------------------------------------------------------
def encoder_grid(rev: RevolutionLike) -> tuple[float, float] | None:
    """(start angle, step) in degrees of the revolution's encoder grid, from its zero-distance samples (they
    are reported at their encoder angle); None with fewer than MIN_ZEROS_FOR_GRID zeros on it."""
    a = np.asarray(rev.angle_deg, float)
    z = np.flatnonzero(np.asarray(rev.distance_mm) == 0)
    if z.size < MIN_ZEROS_FOR_GRID:
        return None
    # Unwrap the angles against a first guess of the grid (one turn over the samples), so that a revolution
    # may start anywhere (a decision window, not only the start flag) and a zero quantised from just below 360
    # to 0 stays in place; the guess is within a few degrees over a turn, the turns 360 apart.
    guess = a[z[0]] + (z - z[0]) * (360.0 / a.size)
    az = a[z] + 360.0 * np.rint((guess - a[z]) / 360.0)
    slope, icpt = np.polyfit(z, az, 1)
    on = np.abs(az - (icpt + slope * z)) <= GRID_RESIDUAL_DEG
    if on.sum() < MIN_ZEROS_FOR_GRID:
        return None
    if not on.all():
        slope, icpt = np.polyfit(z[on], az[on], 1)
    return float(icpt), float(slope)


@dataclass
class _Rev:
    n: int
    t0: float
    t_end: float
    valid: np.ndarray
    quality: np.ndarray
    distance_mm: np.ndarray
    angle_deg: np.ndarray
    grid: tuple[float, float] | None
    yaw_deg: float = math.nan
    """The robot's heading at the revolution's end (a record's odometry), CCW degrees; nan where unknown."""


def _prepare(revs: Iterable[RevolutionLike], limit: int | None = None) -> list[_Rev]:
    """What the fits need of each revolution, compactly (float32 holds the wire's 1/64 deg and 1/4 mm exactly),
    so a long record is read revolution by revolution; at most `limit` of them."""
    out: list[_Rev] = []
    for r in revs:
        if limit is not None and len(out) >= limit:
            break
        d = np.asarray(r.distance_mm, np.float32)
        if d.size == 0:
            continue
        t = np.asarray(r.t_s, float)
        out.append(_Rev(int(d.size), float(t[0]), float(t[-1]), d > 0, np.asarray(r.quality, np.int16), d,
                        np.asarray(r.angle_deg, np.float32), encoder_grid(r),
                        math.degrees(float(getattr(r, "yaw_rad", math.nan)))))
    return out


def _adjacent(revs: list[_Rev]) -> np.ndarray:
    """adj[i]: revolution i+1 follows revolution i directly (no revolution lost between them)."""
    if len(revs) < 2:
        return np.zeros(0, bool)
    dur = np.array([b.t0 - a.t0 for a, b in zip(revs, revs[1:])])
    gap = np.array([b.t0 - a.t_end for a, b in zip(revs, revs[1:])])
    typical = float(np.median(dur))
    return (dur > 0) & (dur < 1.5 * typical) & (gap < 0.5 * typical)


# -- the estimators -------------------------------------------------------------------------------
def _beam_law(revs: list[_Rev]) -> tuple[float, float]:
    """(beam_offset_mm, beam_angle_deg): reported - grid = -beam_angle + asin(offset / d), least squares."""
    offs, dists = [], []
    for r in revs:
        if r.grid is None:
            continue
        k = np.flatnonzero(r.valid)
        enc = r.grid[0] + r.grid[1] * k
        offs.append((r.angle_deg[k] - enc + 180.0) % 360.0 - 180.0)
        dists.append(r.distance_mm[k])
    if not offs:
        return math.nan, math.nan
    off, d = np.concatenate(offs), np.concatenate(dists)
    keep = d >= BEAM_LAW_MIN_MM
    off, d = off[keep], d[keep]
    if off.size < 10 or np.ptp(1.0 / d) <= 0:
        return math.nan, math.nan
    # start: asin(b/d) ~ b/d, linear in (b, beta)
    a_mat = np.column_stack([np.full(d.size, -1.0), np.degrees(1.0 / d)])
    beta, b = np.linalg.lstsq(a_mat, off, rcond=None)[0]
    inlier = np.ones(d.size, bool)
    for it in range(8):
        b = float(np.clip(b, 0.0, 0.9 * d.min()))
        model = -beta + np.degrees(np.arcsin(b / d))
        res = off - model
        if it == 1:  # drop outliers (a grid fit gone wrong, a corrupted sample) once, robustly
            mad = float(np.median(np.abs(res - np.median(res)))) * 1.4826
            inlier = np.abs(res) <= 5.0 * mad + 0.05
        jac = np.column_stack([np.full(d.size, -1.0), np.degrees(1.0 / np.sqrt(d * d - b * b))])
        step = np.linalg.lstsq(jac[inlier], res[inlier], rcond=None)[0]
        beta, b = beta + step[0], b + step[1]
        if abs(step[1]) < 1e-6 and abs(step[0]) < 1e-8:
            break
    return float(b), float(beta)


def _neighbour_valid(r: _Rev, other: _Rev, enc: np.ndarray) -> np.ndarray:
    """For each encoder angle `enc` of r: did `other` return at the same beam direction (nearest grid sample)?

    Where both headings are known, the robot's turn between the two revolutions is undone: the beam's direction
    in the room is heading - (encoder - beam angle) (device angles clockwise), so the same direction is at
    encoder angle enc + (other's heading - r's) in the other revolution."""
    assert other.grid is not None
    turn = (other.yaw_deg - r.yaw_deg + 180.0) % 360.0 - 180.0
    if math.isfinite(turn):
        enc = enc + turn
    # a revolution covers one turn from its start angle: the direction found modulo 360 from there
    j = np.rint(((enc - other.grid[0]) % 360.0) / other.grid[1]).astype(int)
    ok = j < other.n
    out = np.zeros(enc.size, bool)
    out[ok] = other.valid[j[ok]]
    return out


def _dropouts(revs: list[_Rev], adj: np.ndarray) -> tuple[float, float]:
    """(dropout_rate, dropout_run_samples) from the samples whose beam direction returned in the previous and
    the next revolution (so not a geometric zero): their zero share, and P(zero after two zeros) for the run."""
    zeros = total = zz = z_first = 0
    for i in range(1, len(revs) - 1):
        prev, r, nxt = revs[i - 1], revs[i], revs[i + 1]
        if not (adj[i - 1] and adj[i]) or r.grid is None or prev.grid is None or nxt.grid is None:
            continue
        enc = r.grid[0] + r.grid[1] * np.arange(r.n)
        clear = _neighbour_valid(r, prev, enc) & _neighbour_valid(r, nxt, enc)
        zero = ~r.valid
        zeros += int(np.count_nonzero(zero & clear))
        total += int(np.count_nonzero(clear))
        # a zero that follows two zeros: the chain is memoryless, so P(zero | two zeros before) is its P(stay),
        # while a lone zero of another cause (a grazing beam's miss, drawn sample by sample) seldom starts a pair
        three = clear[:-2] & clear[1:-1] & clear[2:]
        two_zeros = three & zero[:-2] & zero[1:-1]
        z_first += int(np.count_nonzero(two_zeros))
        zz += int(np.count_nonzero(two_zeros & zero[2:]))
    if total == 0:
        return math.nan, math.nan
    rate = zeros / total
    stay = zz / z_first if z_first else math.nan
    run = 1.0 / (1.0 - stay) if stay < 1.0 else math.inf
    return float(rate), float(run)


def _sample_rate(revs: list[_Rev], adj: np.ndarray, n: np.ndarray) -> float:
    """Samples per second of the host's clock, from the starts of the revolutions (nan where none follow on).

    Arrival times come in bursts (a read every few ms; the emulator's 10 ms steps), so one revolution's duration
    says little, and the median of those is biased by the bursts' pattern. Instead: within each run of
    revolutions that follow on, the samples between revolution i and i + m/2 over the time between their
    starts, a median over i: each spans half the run (the bursts' error shrinks with the span), and a stall
    or a backlog drained at start-up moves only the few spans that hold it."""
    slopes = []
    breaks = np.flatnonzero(~adj) + 1
    for seg in np.split(np.arange(len(revs)), breaks):
        if seg.size < 4:
            continue
        t0 = np.array([revs[i].t0 for i in seg])
        c = np.concatenate([[0.0], np.cumsum(n[seg])[:-1]])
        k = seg.size // 2
        dt = t0[k:] - t0[:-k]
        ok = dt > 0
        slopes.append((c[k:] - c[:-k])[ok] / dt[ok])
    return float(np.median(np.concatenate(slopes))) if slopes and sum(x.size for x in slopes) else math.nan


def _point_estimates(revs: list[_Rev], nominal_sample_rate_hz: float) -> dict[str, float]:
    adj = _adjacent(revs)
    n = np.array([r.n for r in revs], float)
    sr = _sample_rate(revs, adj, n)
    if not math.isfinite(sr):
        sr = nominal_sample_rate_hz
    steps = np.array([r.grid[1] for r in revs if r.grid is not None])
    if steps.size >= 2:
        scan_rate = sr * float(steps.mean()) / 360.0
        jitter = float(steps.std(ddof=1) / steps.mean())
    else:
        scan_rate, jitter = sr / float(n.mean()), math.nan
    b, beta = _beam_law(revs)
    rate, run = _dropouts(revs, adj)
    valid = np.concatenate([r.valid for r in revs])
    q = np.concatenate([r.quality for r in revs])
    zero_share = float(np.mean(~valid))
    zq = float(np.mean(q[~valid] == 0)) if (~valid).any() else math.nan
    lq = float(np.mean((q[valid] >= 8) & (q[valid] <= 14))) if valid.any() else math.nan
    geometric = 1.0 - (1.0 - zero_share) / (1.0 - rate) if rate < 1.0 else math.nan
    return {
        "scan_rate_hz": scan_rate,
        "rate_jitter_rel": jitter,
        "dropout_rate": rate,
        "dropout_run_samples": run,
        "zero_quality_share": zq,
        "low_quality_share": lq,
        "beam_offset_mm": b,
        "beam_angle_deg": beta,
        "sample_rate_hz": sr,
        "samples_per_revolution": float(n.mean()),
        "zero_share": zero_share,
        "geometric_zero_share": geometric,
    }


def _mode_by_sample_rate(profile, revs: list[_Rev]):
    """The profile's scan mode whose sample rate is nearest the record's (samples over the time they span);
    of modes with the same rate, the typical one or else the first."""
    span = revs[-1].t0 - revs[0].t0 if len(revs) > 1 else 0.0
    if not span > 0:
        raise CalibrationError("the revolutions span no time: the scan mode cannot be told from the sample rate "
                               "(give it)")
    rate = sum(r.n for r in revs[:-1]) / span
    best = min(abs(math.log(m.sample_rate_hz / rate)) for m in profile.scan_modes)
    near = [m for m in profile.scan_modes if abs(math.log(m.sample_rate_hz / rate)) <= best + 1e-9]
    return next((m for m in near if m.name == profile.typical_mode), near[0])


def fit_revolutions(revs: Iterable[RevolutionLike], *, base: str = "A1M8", mode: str | None = "Standard",
                    blocks: int = 10, source: str = "", limit: int | None = None) -> Calibration:
    """Fit every parameter on `revs` (complete revolutions in arrival order, one device, one scan mode).

    A revolution with a `yaw_rad` attribute (PosedRevolution: the robot's heading at its end, odometry) has the
    robot's turn between neighbouring revolutions undone when dropouts are told from geometric zeros.

    base/mode: the device profile and scan mode the record was made with (its header): the plausible sample
    counts and the nominal sample rate come from them; mode None: the mode whose sample rate the record's is
    nearest. In a capsule mode the quality is not carried (the decoder sets it), so the quality mix is not
    fitted (nan). limit: fit the first `limit` revolutions only. CalibrationError for too few usable ones.
    """
    return _fit_prepared(_prepare(revs, limit), base, mode, blocks, source)


def _fit_prepared(prepared: list[_Rev], base: str, mode: str | None, blocks: int, source: str) -> Calibration:
    from runtime.lidar.profiles import get_profile
    from runtime.lidar.protocol import TYPE_SCAN

    profile = get_profile(base)
    if not prepared:
        raise CalibrationError("no revolutions")
    inferred = mode is None
    scan_mode = _mode_by_sample_rate(profile, prepared) if inferred else profile.mode(mode)
    lo, hi = profile.plausible_samples(scan_mode)
    usable = [r for r in prepared if lo <= r.n <= hi]
    rejected = len(prepared) - len(usable)
    if len(usable) < MIN_REVOLUTIONS:
        raise CalibrationError(f"{len(usable)} complete revolutions with {lo}-{hi} samples ({rejected} others): "
                               f"at least {MIN_REVOLUTIONS} are needed")
    without_grid = sum(r.grid is None for r in usable)
    if without_grid == len(usable):
        raise CalibrationError(f"no revolution has {MIN_ZEROS_FOR_GRID} zero-distance samples on its encoder "
                               "grid: the grid (and with it the triangulation law and the dropouts) is unknown")
    nominal = scan_mode.sample_rate_hz
    est = _point_estimates(usable, nominal)
    k = max(2, min(blocks, len(usable) // 10))
    parts = [_point_estimates(usable[i * len(usable) // k:(i + 1) * len(usable) // k], nominal) for i in range(k)]
    values = {}
    for key in (*LIDAR_KEYS, *FIT_KEYS):
        vals = np.array([p[key] for p in parts], float)
        se = float(vals.std(ddof=1) / math.sqrt(k)) if np.all(np.isfinite(vals)) else math.nan
        values[key] = FitValue(est[key], se)
    legacy = scan_mode.answer_type == TYPE_SCAN
    if not legacy:
        for key in ("zero_quality_share", "low_quality_share"):
            values[key] = FitValue(math.nan, math.nan)
    cal = Calibration(base, scan_mode.name, len(usable), values, rejected, without_grid, k, nominal, source)
    if inferred:
        cal.notes.append(f"scan mode {scan_mode.name}: inferred from the sample rate")
    if not legacy:
        cal.notes.append(f"{scan_mode.name} sends capsules, which carry no quality: the quality mix is not fitted")
    if without_grid:
        cal.notes.append(f"{without_grid} revolutions had fewer than {MIN_ZEROS_FOR_GRID} zeros on their grid")
    if rejected:
        cal.notes.append(f"{rejected} revolutions with a sample count outside {lo}-{hi} left out")
    return cal


# -- the profile file -----------------------------------------------------------------------------
def _toml_number(v: float) -> str:
    if not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return f"{v:.8g}" if "e" not in f"{v:.8g}" else repr(float(v))


def _toml_string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def calibration_toml(cal: Calibration) -> str:
    """The calibration as a lidar profile file (sim/lidar/calibrated.py `load_lidar_profile` reads it).

    [lidar] holds the values the simulator takes; a value that could not be fitted (nan) is left out, so the
    base profile's stays. [fit] holds the revolutions used, the other figures and every standard error.
    """
    out = [f"# lidarpilot lidar profile: {cal.base} ({cal.mode}) calibrated by `lidarpilot calibrate`"
           f"{f' from {cal.source}' if cal.source else ''}",
           f"# {cal.revolutions} revolutions; each value +- its standard error (batch means over {cal.blocks} "
           "blocks; docs/calibrate.md)", "", "[lidar]", f"base = {_toml_string(cal.base)}",
           f"mode = {_toml_string(cal.mode)}"]
    for key in LIDAR_KEYS:
        fv = cal.values[key]
        if math.isfinite(fv.value):
            out.append(f"{key} = {_toml_number(fv.value)}  # +- {fv.se:.2g}")
        else:
            out.append(f"# {key}: not determined by this record")
    out += ["", "[fit]", f"revolutions = {cal.revolutions}", f"rejected_revolutions = {cal.rejected}",
            f"revolutions_without_grid = {cal.without_grid}", f"blocks = {cal.blocks}",
            f"source = {_toml_string(cal.source)}",
            f"nominal_sample_rate_hz = {_toml_number(cal.nominal_sample_rate_hz)}"]
    out += [f"{key} = {_toml_number(cal.values[key].value)}" for key in FIT_KEYS]
    out += ["", "[fit.se]"]
    out += [f"{key} = {_toml_number(fv.se)}" for key, fv in cal.values.items()]
    return "\n".join(out) + "\n"


# -- the command ----------------------------------------------------------------------------------
def record_device(header: dict, lidar_setup: dict, contract_lidar_model: str) -> tuple[str, str | None]:
    """(profile name, scan mode or None) of the lidar a flight record was made with: what the device said at
    start-up (the record's "lidar_setup" metadata: model and mode), else the daemon's configured [lidar] model
    and mode (its header's config), else the model the policy's contract names and no mode (fit_revolutions
    then tells it from the sample rate)."""
    cfg = header.get("config") if isinstance(header.get("config"), dict) else {}
    lidar = cfg.get("lidar") if isinstance(cfg.get("lidar"), dict) else {}

    def text(d: dict, key: str) -> str:
        return d.get(key) if isinstance(d.get(key), str) else ""

    model = text(lidar_setup, "model") or text(lidar, "model") or contract_lidar_model or "A1M8"
    return model, text(lidar_setup, "mode") or text(lidar, "mode") or None


def _lidar_setup(rec) -> dict:
    """The first "lidar_setup" metadata record met while reading the record (values are JSON text)."""
    for name, values in rec.metadata:
        if name == "lidar_setup":
            out = {}
            for k, v in values.items():
                try:
                    out[k] = json.loads(v)
                except ValueError:
                    out[k] = v
            return out
    return {}


@dataclass(frozen=True)
class PosedRevolution:
    """A revolution's samples with the robot's heading at its end (what a record's decision carries)."""

    angle_deg: np.ndarray
    distance_mm: np.ndarray
    quality: np.ndarray
    t_s: np.ndarray
    yaw_rad: float


def _record_revolutions(rec) -> Iterator[PosedRevolution]:
    from runtime.flight.samples import revolutions

    for r in revolutions(rec):
        v = r.revolution
        yield PosedRevolution(v.angle_deg, v.distance_mm, v.quality, v.t_s, float(r.pose[2]))


def calibrate_command(argv: list[str]) -> int:
    """`lidarpilot calibrate RECORD --out FILE.toml`: fit, print the table, write the profile; exit 2 on bad
    input (one line)."""
    ap = argparse.ArgumentParser(prog="lidarpilot calibrate",
                                 description="Fit the simulated lidar's parameters from a flight record's raw "
                                 "revolutions (no map needed) and write them as a lidar profile (docs/calibrate.md).")
    ap.add_argument("record", help="a flight record (lidarpilot run --record FILE.mcap)")
    ap.add_argument("--out", required=True, metavar="FILE.toml", help="the lidar profile to write")
    ap.add_argument("--base", metavar="NAME", help="the device profile the record's lidar is (default: the record's "
                    "configured lidar model, else its contract's)")
    ap.add_argument("--mode", metavar="NAME", help="the scan mode it ran (default: the record's configured mode, "
                    "else the mode whose sample rate the record's is nearest)")
    ap.add_argument("--blocks", type=int, default=10, help="blocks for the standard errors (default 10)")
    ap.add_argument("--max-revolutions", type=int, default=20000, metavar="N",
                    help="fit the first N revolutions (default 20000: about 40 minutes at 8 Hz, ~60 MB)")
    args = ap.parse_args(argv)
    if args.blocks < 2 or args.max_revolutions < MIN_REVOLUTIONS:
        ap.error(f"--blocks must be >= 2 and --max-revolutions >= {MIN_REVOLUTIONS}")
    from runtime.flight.mcap_reader import open_record
    from runtime.flight.samples import record_contract
    from runtime.record import RecordError

    try:
        with open_record(args.record) as rec:
            contract_model = record_contract(rec).lidar_model
            prepared = _prepare(_record_revolutions(rec), args.max_revolutions)
            base, mode = record_device(rec.header, _lidar_setup(rec), contract_model)
            cal = _fit_prepared(prepared, args.base or base, args.mode or mode, args.blocks, Path(args.record).name)
            cut = rec.cut_reason if rec.truncated_at_offset is not None else None
    except RecordError as e:
        return _fail(str(e))
    except (CalibrationError, ValueError) as e:  # ValueError: an unknown --base or --mode
        return _fail(f"record {args.record}: {e}")
    if cut:
        cal.notes.append(f"the record is cut ({cut}): fitted to its last complete decision")
    try:
        Path(args.out).write_text(calibration_toml(cal), encoding="utf-8")
    except OSError as e:
        return _fail(f"--out {args.out}: {e.strerror or e}")
    print(cal.table())
    print(f"wrote {args.out}")
    return 0


def _fail(message: str) -> int:
    print(f"lidarpilot calibrate: error: {message}", file=sys.stderr)
    return 2
