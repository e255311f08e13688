"""`lidarpilot train | evaluate | export`: entry points `xxx_command(argv) -> int` (pyproject.toml).

Each parses its own arguments (prog "lidarpilot xxx") and returns an exit code; runtime.cli loads only
the one asked for, so the robot's install never imports torch.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

__all__ = ["train_command", "evaluate_command", "export_command"]


def _world_arg(text: str) -> str:
    """'paper', 'random', 'mix', 'random:SEED', a family NAME or NAME:SEED (docs/worlds.md) or an existing TOML
    file; load_world gives a family's one-line errors (an unknown name, a seed that is not an integer)."""
    from sim.world.world import family_names

    if text in ("paper", "random", "mix") or text.startswith("random:") or text.split(":", 1)[0] in family_names():
        return text
    if not Path(text).is_file():
        raise argparse.ArgumentTypeError(f"world {text!r}: not 'paper', 'random', 'mix', a family "
                                         f"({', '.join(family_names())}) nor an existing file")
    return text


def _lidar_args(ap: argparse.ArgumentParser, model_help: str, mode_help: str) -> None:
    from runtime.lidar.profiles import PROFILES

    ap.add_argument("--lidar-model", metavar="NAME", choices=list(PROFILES),
                    help=f"{model_help} ({', '.join(PROFILES)})")
    ap.add_argument("--lidar-mode", metavar="NAME", help=f"{mode_help} (the profile's mode names, e.g. Standard, "
                    "Express, Boost, Sensitivity, DenseBoost)")


def train_command(argv: list[str]) -> int:
    from training.presets import PRESETS, get_preset, parse_override

    ap = argparse.ArgumentParser(
        prog="lidarpilot train",
        description="Train the paper's DQN in the simulator (CSV log, checkpoints, plots in --out).")
    ap.add_argument("--preset", default="paper", choices=list(PRESETS), help="hyperparameter preset")
    ap.add_argument("--world", default="paper", type=_world_arg,
                    help="paper | random (fresh arena per episode) | mix (paper or random) | FILE.toml")
    ap.add_argument("--steps", type=int, default=300_000, help="env steps, summed over parallel envs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="run directory, e.g. runs/NAME")
    ap.add_argument("--resume", action="store_true",
                    help="continue the run in --out from last.pt (with --set: change those fields from here on)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a preset field, e.g. --set learning_rate=3e-4 (repeatable)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--keep-checkpoints", action="store_true",
                    help="save every evaluated network as OUT/evals/step-N.pt, for choosing one afterwards")
    _lidar_args(ap, "simulate this lidar profile (default: the preset's, A1M8); the contract records it",
                "... in this scan mode (default: the preset's, Standard)")
    ap.add_argument("--lidar-profile", metavar="FILE.toml",
                    help="train on a calibrated device: the lidar profile `lidarpilot calibrate` wrote (its base "
                    "is the lidar model simulated; docs/calibrate.md)")
    args = ap.parse_args(argv)
    if args.steps < 1:
        ap.error("--steps must be >= 1")
    if args.lidar_profile:
        from sim.lidar.calibrated import LidarProfileError, load_lidar_profile

        try:
            base = load_lidar_profile(args.lidar_profile)[0].name
        except LidarProfileError as e:
            print(f"lidarpilot train: --lidar-profile {e}", file=sys.stderr)
            return 2
        if args.lidar_model not in (None, base):
            ap.error(f"--lidar-model {args.lidar_model}: --lidar-profile {args.lidar_profile} is a {base}")
        args.lidar_model = base
    try:
        sets = dict(parse_override(s) for s in args.set)
        if args.lidar_profile:
            sets["lidar_profile"] = str(Path(args.lidar_profile).resolve())
        sets.update({k: v for k, v in (("lidar_model", args.lidar_model), ("lidar_mode", args.lidar_mode))
                     if v is not None})
        preset = get_preset(args.preset, **sets)
    except ValueError as e:
        ap.error(str(e))

    import signal

    from training.plots import plot_training
    from training.train import train

    def _sigterm(signum, frame):  # `kill PID` saves a checkpoint like Ctrl-C
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _sigterm)
    # Ctrl-C / kill -INT saves a checkpoint even where SIGINT was inherited ignored: a job started in the
    # background by a non-interactive shell (`make test &`, nohup, CI) ignores it, and Python then installs
    # no KeyboardInterrupt handler of its own, so the signal would do nothing at all. (The training loop
    # itself turns both signals into a stop request: training/train.py _StopRequests.)
    signal.signal(signal.SIGINT, signal.default_int_handler)

    try:
        overrides = sets if args.resume else None
        res = train(preset, args.world, args.steps, args.seed, args.out, resume=args.resume,
                    progress=not args.no_progress, resume_overrides=overrides,
                    keep_checkpoints=args.keep_checkpoints)
    except (FileExistsError, FileNotFoundError) as e:
        print(f"lidarpilot train: {e}", file=sys.stderr)
        return 2
    try:
        plot_training(args.out)
    except Exception as e:  # plots are a convenience; never lose a finished run over one
        print(f"lidarpilot train: could not plot: {e}", file=sys.stderr)
    state = "interrupted, checkpoint saved" if res.interrupted else "done"
    print(f"{state}: {res.steps} steps, {res.episodes} episodes, {res.wall_s:.0f} s; best eval score "
          f"{res.best_score:.3f} at step {res.best_step}; run in {res.out_dir}")
    return 130 if res.interrupted else 0


def evaluate_command(argv: list[str]) -> int:
    from training.baselines import BASELINES

    ap = argparse.ArgumentParser(
        prog="lidarpilot evaluate",
        description="Evaluate an exported ONNX model (through the runtime's loader) or a classical "
                    "controller on seeded one-goal episodes.")
    ap.add_argument("--model", help=f"FILE.onnx (required unless --policy is one of {', '.join(BASELINES)})")
    ap.add_argument("--policy", default="onnx", choices=["onnx", *BASELINES],
                    help=f"onnx: the model file; {' / '.join(BASELINES)}: classical reactive controllers")
    ap.add_argument("--world", default="paper", type=_world_arg, help="paper | random | FILE.toml")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the metrics here")
    ap.add_argument("--png", help="trajectories PNG (default: next to --json, else none)")
    ap.add_argument("--start-clearance", type=float, default=None, metavar="M",
                    help="starts at least M m from every surface (default 0.5: EVAL_START_CLEARANCE_M)")
    ap.add_argument("--randomise", action="store_true",
                    help="evaluate under the 'robust' preset's domain randomisation")
    ap.add_argument("--shield", action="store_true",
                    help="apply the runtime supervisor's too_close shield (default settings), as the daemon "
                         "does: a blocked choice gives way to the next best clear action, none clear stops")
    _lidar_args(ap, "simulate this lidar profile (default: the model's contract's)",
                "... in this scan mode (default: the contract's, where the profile has it)")
    ap.add_argument("--decision-window", choices=["revolution", "fov"], default=None,
                    help="decide at the start flag (revolution) or when the field of view's window closes "
                         "(fov; runtime/lidar/window.py); default: the model's contract's")
    ap.add_argument("--suite", choices=["indoor"],
                    help="every world family of the suite, --episodes each, the same seeds for --model and every "
                         "--baseline, one table and the paired comparison (training/suite.py)")
    ap.add_argument("--baseline", action="append", default=[], choices=list(BASELINES),
                    help="with --suite: a classical controller beside the model (repeat for several)")
    ap.add_argument("--families", metavar="F1,F2",
                    help="with --suite: only these families (default: all of the suite's)")
    ap.add_argument("--preset", default="paper",
                    help="with --suite and no --model: the preset whose action table the baselines drive")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    if args.suite:
        from training.suite import suite_command

        return suite_command(args, ap)
    if args.policy == "onnx" and not args.model:
        ap.error("--model FILE.onnx is required (or --policy dwa)")

    from runtime.compat import device_differences
    from runtime.config import SupervisorSettings
    from runtime.contract import PolicyContract
    from runtime.policy import PolicyError
    from training.baselines import make_baseline
    from training.env import contract_from_preset
    from training.evaluate import (
        EVAL_START_CLEARANCE_M,
        data_age,
        evaluate_policy,
        format_summary,
        load_onnx_policy,
        preset_for_contract,
        simulated_lidar,
        simulated_setup,
        summarise,
        write_json,
    )
    from training.presets import PaperPreset, RobustPreset

    base = RobustPreset() if args.randomise else PaperPreset()
    if args.policy == "onnx":
        try:
            policy = load_onnx_policy(args.model)
        except PolicyError as e:
            print(f"lidarpilot evaluate: {e}", file=sys.stderr)
            return 2
        contract: PolicyContract = policy.contract
    else:
        contract = contract_from_preset(base)
        if args.model:  # compare on the model's own contract (actions, ranges)
            contract = load_onnx_policy(args.model).contract
        policy = make_baseline(args.policy, contract)
    if args.decision_window is not None:  # the same network, decided at another time
        contract = dataclasses.replace(contract, decision_window=args.decision_window)
    preset = preset_for_contract(contract, base)
    try:
        preset = simulated_lidar(preset, args.lidar_model, args.lidar_mode)
    except ValueError as e:
        ap.error(str(e))
    differences = device_differences(contract, simulated_setup(preset))
    for d in differences:
        print(f"lidarpilot evaluate: {'UNSAFE, the daemon would refuse: ' if d.unsafe else ''}{d.message}",
              file=sys.stderr)
    clearance = EVAL_START_CLEARANCE_M if args.start_clearance is None else args.start_clearance
    if not clearance > 0:
        ap.error("--start-clearance must be > 0")
    preset = dataclasses.replace(preset, start_clearance_m=clearance)
    results = evaluate_policy(policy, args.world, preset, args.episodes, args.seed,
                              record_trajectories=min(args.episodes, 25),
                              domain_randomisation=args.randomise,
                              shield=SupervisorSettings() if args.shield else None, contract=contract)
    metrics = {**summarise(results), **data_age(results)}
    label = (f"{args.policy}{' + shield' if args.shield else ''} on {args.world}, "
             f"{preset.lidar_model} {preset.lidar_mode}, decided per {contract.decision_window}")
    shield_info, shield_text = {}, ""
    if args.shield:
        shield_info = {"shield_overrides": sum(r.shield_overrides for r in results),
                       "shield_stops": sum(r.shield_stops for r in results)}
        shield_text = f"  shield overrides {shield_info['shield_overrides']} stops {shield_info['shield_stops']}"
    print(f"{label}: {format_summary(metrics)}{shield_text}")
    png = args.png or (str(Path(args.json).with_suffix(".png")) if args.json else None)
    if args.json:  # the metrics first (write_json creates the directory): a failed plot must not lose them
        write_json(args.json, {
            **metrics, "world": args.world, "seed": args.seed, "policy": args.policy,
            "model": args.model, "randomised": args.randomise, "start_clearance_m": clearance,
            "shield": args.shield, **shield_info, "trajectories_png": png,
            "lidar_model": preset.lidar_model, "lidar_mode": preset.lidar_mode,
            "decision_window": contract.decision_window,
            "device_differences": [dataclasses.asdict(d) for d in differences],
            "per_episode": [r.to_dict() for r in results],
        })
    if png:
        from training.plots import plot_trajectories

        try:
            Path(png).parent.mkdir(parents=True, exist_ok=True)
            plot_trajectories(results, png, title=label)
        except Exception as e:
            print(f"lidarpilot evaluate: could not write {png}: {e}", file=sys.stderr)
            return 1
    return 0


def export_command(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="lidarpilot export",
        description="Export a checkpoint to one self-contained ONNX file carrying its contract.")
    source = ap.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="best.pt or last.pt of a run")
    source.add_argument("--model", help="an exported FILE.onnx, copied with its contract changed (the network "
                                        "untouched): with --decision-window")
    ap.add_argument("--out", required=True, help="FILE.onnx")
    ap.add_argument("--eval-json", action="append", default=[],
                    help="evaluation JSON(s) to record in the file's metadata (repeatable)")
    ap.add_argument("--decision-window", choices=["revolution", "fov"], default=None,
                    help="with --model: the decision window the copy's contract records")
    args = ap.parse_args(argv)
    if (args.model is None) != (args.decision_window is None):
        ap.error("--decision-window goes with --model (and --model needs a change to make)")

    from training.export import export_checkpoint, recontract

    evals = {}
    for path in args.eval_json:
        d = json.loads(Path(path).read_text(encoding="utf-8"))
        d.pop("per_episode", None)
        evals[str(d.get("world", path))] = d
    try:
        if args.model is not None:
            report = recontract(args.model, args.out, evaluation=evals or None,
                                decision_window=args.decision_window)
        else:
            report = export_checkpoint(args.checkpoint, args.out, evaluation=evals or None)
    except FileNotFoundError as e:
        print(f"lidarpilot export: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # onnx's own errors for a file that is not a model: one line, not a traceback
        if args.model is None:
            raise
        print(f"lidarpilot export: {args.model}: {str(e).splitlines()[0] if str(e) else type(e).__name__}",
              file=sys.stderr)
        return 2
    against = "onnxruntime on both files" if args.model is not None else "onnxruntime vs torch"
    print(f"wrote {args.out} ({report.size_bytes} bytes); onnx.checker ok; {against} on "
          f"{report.n_compared} observations: max abs error {report.max_abs_error:.3g}")
    if report.max_abs_error >= 1e-5:
        print("lidarpilot export: max abs error >= 1e-5", file=sys.stderr)
        return 1
    return 0

