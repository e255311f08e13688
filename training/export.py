"""Export a trained Q-network to one self-contained ONNX file that carries its whole contract.

- torch.onnx.export (torch 2.13's dynamo exporter, which needs onnxscript) with external_data=False:
  by default it would write the weights into a separate FILE.onnx.data that a copy to the robot loses.
- Input "observation" float32[batch, 183]; output "q_values" float32[batch, 5] (batch is dynamic).
- metadata_props: PolicyContract.to_metadata(...) (observation spec, action table, decision rate, lidar
  model, goal radius) plus lidarpilot.training (preset name and every hyperparameter, world, steps,
  seed) and lidarpilot.evaluation (the results it was exported with).
- Checked with onnx.checker (full check) and by comparing onnxruntime against torch on 1,000
  observations drawn over the observation bounds: the max abs error is reported and must be < 1e-5.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from runtime.contract import PolicyContract
from runtime.observation import observation_bounds
from training.dqn import QNetwork
from training.presets import preset_from_dict

__all__ = ["ExportReport", "export_network", "export_checkpoint", "recontract", "INPUT_NAME", "OUTPUT_NAME",
           "MAX_ABS_ERROR"]

INPUT_NAME = "observation"
OUTPUT_NAME = "q_values"
MAX_ABS_ERROR = 1e-5


@dataclass
class ExportReport:
    path: Path
    size_bytes: int
    n_compared: int
    max_abs_error: float
    metadata: dict[str, str]


def export_network(
    net: QNetwork,
    contract: PolicyContract,
    out: str | Path,
    *,
    extra: dict[str, Any] | None = None,
    n_compare: int = 1000,
    seed: int = 0,
) -> ExportReport:
    """Write `net` to `out` as ONNX with the contract in metadata_props; verify it; report."""
    import onnx
    import onnxruntime as ort

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if net.obs_size != contract.observation.obs_size or net.n_actions != contract.actions.n:
        raise ValueError(f"network {net.obs_size} -> {net.n_actions} does not match the contract's "
                         f"{contract.observation.obs_size} -> {contract.actions.n}")
    net = net.eval()
    dummy = torch.zeros(1, net.obs_size, dtype=torch.float32)
    batch = torch.export.Dim("batch", min=1, max=4096)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # torch.export's own deprecation noise
        torch.onnx.export(
            net, (dummy,), str(out),
            input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
            dynamic_shapes={"obs": {0: batch}},
            external_data=False, dynamo=True, verbose=False,
        )
    stray = out.with_name(out.name + ".data")
    if stray.exists():
        raise RuntimeError(f"the exporter wrote external weights to {stray}; the file would not be self-contained")
    model = onnx.load(str(out), load_external_data=False)
    md = contract.to_metadata(extra=extra)
    del model.metadata_props[:]
    for k, v in md.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    model.doc_string = "lidarpilot DQN policy: observation[183] -> q_values[5]; contract in metadata_props"
    model.producer_name = "lidarpilot"
    onnx.checker.check_model(model, full_check=True)
    onnx.save_model(model, str(out), save_as_external_data=False)

    # onnxruntime against torch on observations spread over the whole observation box
    low, high = observation_bounds(contract.observation)
    rng = np.random.default_rng(seed)
    x = rng.uniform(low, high, size=(n_compare, net.obs_size)).astype(np.float32)
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    q_ort = sess.run([OUTPUT_NAME], {INPUT_NAME: x})[0]
    with torch.no_grad():
        q_torch = net(torch.from_numpy(x)).numpy()
    err = float(np.max(np.abs(q_ort - q_torch)))
    # the same on single observations, as the robot runs it
    for i in range(0, n_compare, max(n_compare // 20, 1)):
        q1 = sess.run([OUTPUT_NAME], {INPUT_NAME: x[i:i + 1]})[0]
        err = max(err, float(np.max(np.abs(q1[0] - q_torch[i]))))
    return ExportReport(out, out.stat().st_size, n_compare, err, md)


def export_checkpoint(
    checkpoint: str | Path, out: str | Path, *, evaluation: dict[str, Any] | None = None
) -> ExportReport:
    """Export best.pt or last.pt. Evaluation results default to the checkpoint's own greedy evaluation."""
    path = Path(checkpoint)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} not found")
    ck = torch.load(path, map_location="cpu", weights_only=True)
    q_state = ck["q"] if "q" in ck else ck["agent"]["q"]
    preset = preset_from_dict(ck["preset"])
    contract = PolicyContract.from_json(ck["contract"])
    net = QNetwork(contract.observation.obs_size, contract.actions.n, preset.hidden_sizes)
    net.load_state_dict(q_state)
    if evaluation is None and "eval" in ck:
        evaluation = {"during_training": json.loads(ck["eval"])}
    extra = {
        "training": {
            "preset": preset.name,
            "hyperparameters": preset.to_dict(),
            "world": ck["world"],
            "seed": int(ck["seed"]),
            "steps": int(ck["step"]),
            "episodes": int(ck["episode"]),
            "wall_clock_s": round(float(ck["wall_s"]), 1),
            "checkpoint": path.name,
        },
        "evaluation": evaluation or {},
    }
    return export_network(net, contract, out, extra=extra)


def recontract(
    model: str | Path, out: str | Path, *, evaluation: dict[str, Any] | None = None, n_compare: int = 1000,
    seed: int = 0, **changes: Any,
) -> ExportReport:
    """Copy an exported `model` to `out` with its contract changed (`changes`: PolicyContract fields, e.g.
    decision_window="fov"), the network untouched: the same weights decided under another rule. The other
    metadata (lidarpilot.training, ...) is kept; `evaluation` replaces lidarpilot.evaluation. Checked with
    onnx.checker and by comparing both files' outputs in onnxruntime (max_abs_error: 0 for a faithful copy).
    ContractError for a file without a valid contract or a bad change; ValueError for an unknown field."""
    import dataclasses

    import onnx
    import onnxruntime as ort

    src, out = Path(model), Path(out)
    m = onnx.load(str(src), load_external_data=False)
    md = {p.key: p.value for p in m.metadata_props}
    contract = PolicyContract.from_metadata(md)
    unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(PolicyContract)})
    if unknown:
        raise ValueError(f"recontract: no contract field {', '.join(unknown)}")
    new = dataclasses.replace(contract, **changes)
    extras = {k: v for k, v in md.items() if k not in contract.to_metadata()}
    if evaluation is not None:
        extras["lidarpilot.evaluation"] = json.dumps(evaluation, sort_keys=True)
    new_md = {**new.to_metadata(), **extras}
    del m.metadata_props[:]
    for k, v in new_md.items():
        entry = m.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(m, full_check=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save_model(m, str(out), save_as_external_data=False)

    low, high = observation_bounds(new.observation)
    x = np.random.default_rng(seed).uniform(low, high, size=(n_compare, new.observation.obs_size)).astype(np.float32)
    q = [ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).run([OUTPUT_NAME], {INPUT_NAME: x})[0]
         for p in (src, out)]
    return ExportReport(out, out.stat().st_size, n_compare, float(np.max(np.abs(q[0] - q[1]))), new_md)

