"""ONNX export: one self-contained file, onnx.checker, onnxruntime == torch, the contract inside."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from runtime.contract import PolicyContract
from runtime.policy import Policy, PolicyError
from training.cli import export_command
from training.dqn import DQNAgent, QNetwork
from training.env import contract_from_preset
from training.export import INPUT_NAME, OUTPUT_NAME, export_checkpoint, export_network
from training.presets import get_preset


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A best.pt as train() writes it, from a randomly initialised agent (no training needed)."""
    preset = get_preset("fast")
    agent = DQNAgent(preset, 183, 5, seed=11)
    path = tmp_path_factory.mktemp("ck") / "best.pt"
    torch.save({"q": agent.q.state_dict(), "preset": preset.to_dict(), "world": "mix", "seed": 11,
                "step": 1234, "episode": 56, "wall_s": 78.9, "contract": contract_from_preset(preset).to_json(),
                "eval": json.dumps({"paper": {"success_rate": 0.5}})}, path)
    return path, agent


def test_export_is_self_contained_checked_and_matches_torch(tmp_path):
    torch.manual_seed(0)
    net = QNetwork()
    contract = contract_from_preset(get_preset("paper"))
    out = tmp_path / "m.onnx"
    report = export_network(net, contract, out, extra={"training": {"steps": 1}})
    assert out.exists() and not (tmp_path / "m.onnx.data").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]
    model = onnx.load(str(out))
    onnx.checker.check_model(model, full_check=True)
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer)
    assert report.n_compared == 1000 and report.max_abs_error < 1e-5
    # dynamic batch, input/output names
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(1).random((7, 183), dtype=np.float32)
    q = sess.run([OUTPUT_NAME], {INPUT_NAME: x})[0]
    assert q.shape == (7, 5)
    np.testing.assert_allclose(q, net(torch.from_numpy(x)).detach().numpy(), atol=1e-5)
    # the contract round-trips through metadata_props
    md = {p.key: p.value for p in model.metadata_props}
    assert PolicyContract.from_metadata(md) == contract
    assert json.loads(md["lidarpilot.training"]) == {"steps": 1}


def test_export_checkpoint_records_training_and_evaluation(checkpoint, tmp_path):
    path, agent = checkpoint
    out = tmp_path / "policy.onnx"
    report = export_checkpoint(path, out)
    md = report.metadata
    training = json.loads(md["lidarpilot.training"])
    assert training["preset"] == "fast" and training["steps"] == 1234 and training["seed"] == 11
    assert training["world"] == "mix"
    assert training["hyperparameters"]["double_dqn"] is True
    assert training["hyperparameters"]["learning_rate"] == get_preset("fast").learning_rate
    assert json.loads(md["lidarpilot.evaluation"]) == {"during_training": {"paper": {"success_rate": 0.5}}}
    # the runtime's own loader accepts it and acts exactly like the torch net
    policy = Policy.load(out)
    assert policy.contract == contract_from_preset(get_preset("fast"))
    obs = np.random.default_rng(2).random(183, dtype=np.float32)
    a, q = policy.act(obs)
    q_t = agent.q(torch.from_numpy(obs)[None])[0].detach().numpy()
    np.testing.assert_allclose(q, q_t, atol=1e-5)
    assert a == int(np.argmax(q_t))


def test_export_command(checkpoint, tmp_path, capsys):
    path, _ = checkpoint
    ev = tmp_path / "paper.json"
    ev.write_text(json.dumps({"world": "paper", "success_rate": 0.97, "episodes": 500, "per_episode": [1, 2]}))
    out = tmp_path / "cli.onnx"
    assert export_command(["--checkpoint", str(path), "--out", str(out), "--eval-json", str(ev)]) == 0
    printed = capsys.readouterr().out
    assert "max abs error" in printed and "onnx.checker ok" in printed
    md = Policy.load(out).session.get_modelmeta().custom_metadata_map
    assert json.loads(md["lidarpilot.evaluation"]) == {"paper": {"world": "paper", "success_rate": 0.97,
                                                                  "episodes": 500}}
    assert export_command(["--checkpoint", str(tmp_path / "nope.pt"), "--out", str(out)]) == 2


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_runtime_refuses_a_file_without_the_contract(tmp_path):
    net = QNetwork().eval()
    bare = tmp_path / "bare.onnx"
    torch.onnx.export(net, (torch.zeros(1, 183),), str(bare), input_names=["observation"],
                      output_names=["q_values"], external_data=False, dynamo=True)
    with pytest.raises(PolicyError, match="contract"):
        Policy.load(bare)


def test_mismatched_network_is_refused(tmp_path):
    with pytest.raises(ValueError, match="does not match the contract"):
        export_network(QNetwork(n_actions=3), contract_from_preset(get_preset("paper")), tmp_path / "x.onnx")
