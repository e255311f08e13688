"""runtime.policy: real onnxruntime sessions over ONNX files built with the onnx helper API."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from runtime.config import LidarSettings
from runtime.contract import ActionTable, ObservationSpec, PolicyContract
from runtime.policy import NonFiniteOutput, Policy, PolicyError
from tests.policy_models import make_mlp_model

LIDAR = LidarSettings(device="/dev/null")


def numpy_forward(path, obs: np.ndarray) -> np.ndarray:
    """The same MLP evaluated with numpy from the file's initialisers (Gemm transB=1, Relu between)."""
    m = onnx.load(str(path))
    init = {t.name: numpy_helper.to_array(t).astype(np.float64) for t in m.graph.initializer}
    x = obs.astype(np.float64)[None]
    k = 0
    while f"W{k}" in init:
        x = x @ init[f"W{k}"].T + init[f"B{k}"]
        if f"W{k + 1}" in init:
            x = np.maximum(x, 0.0)
        k += 1
    return x[0]


def test_act_returns_argmax_and_the_networks_q_values(tmp_path):
    path = make_mlp_model(tmp_path / "m.onnx", seed=3)
    pol = Policy.load(path, LIDAR)
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs = rng.random(183, dtype=np.float32)
        action, q = pol.act(obs)
        want = numpy_forward(path, obs)
        assert q.shape == (5,) and q.dtype == np.float32
        np.testing.assert_allclose(q, want, rtol=1e-4, atol=1e-5)
        assert action == int(np.argmax(q))
    assert pol.contract == PolicyContract()
    assert len(pol.sha256) == 64


def test_session_is_single_threaded_and_sequential(tmp_path):
    import onnxruntime as ort

    pol = Policy.load(make_mlp_model(tmp_path / "m.onnx"), LIDAR)
    so = pol.session.get_session_options()
    assert so.intra_op_num_threads == 1
    assert so.execution_mode == ort.ExecutionMode.ORT_SEQUENTIAL


def test_contract_with_extras_is_read(tmp_path):
    contract = PolicyContract(observation=ObservationSpec(max_range_m=3.0), decision_rate_hz=7.5)
    pol = Policy.load(make_mlp_model(tmp_path / "m.onnx", contract), LIDAR)
    assert pol.contract.observation.max_range_m == 3.0
    assert pol.contract.decision_rate_hz == 7.5


def test_missing_contract_is_refused(tmp_path):
    with pytest.raises(PolicyError, match="missing the contract key"):
        Policy.load(make_mlp_model(tmp_path / "m.onnx", with_metadata=False), LIDAR)


def test_missing_key_is_named(tmp_path):
    with pytest.raises(PolicyError, match="lidarpilot.actions"):
        Policy.load(make_mlp_model(tmp_path / "m.onnx", drop_keys=("lidarpilot.actions",)), LIDAR)


def test_malformed_contract_entry_is_named(tmp_path):
    obs = json.loads(PolicyContract().to_metadata()["lidarpilot.observation"])
    del obs["fov_deg"]
    path = make_mlp_model(tmp_path / "m.onnx", metadata_overrides={"lidarpilot.observation": json.dumps(obs)})
    with pytest.raises(PolicyError, match="observation.fov_deg"):
        Policy.load(path, LIDAR)


@pytest.mark.parametrize("contract,lidar,field", [
    (PolicyContract(lidar_model="A2M8"), LIDAR, "lidar_model"),
    (PolicyContract(observation=ObservationSpec(mount_yaw_deg=180.0)), LIDAR, "observation.mount_yaw_deg"),
    (PolicyContract(), LidarSettings(device="x", mount_yaw_deg=90.0), "observation.mount_yaw_deg"),
    (PolicyContract(observation=ObservationSpec(min_range_m=0.05)), LIDAR, "observation.min_range_m"),
    (PolicyContract(observation=ObservationSpec(max_range_m=14.0)), LIDAR, "observation.max_range_m"),
    (PolicyContract(), LidarSettings(device="x", max_range_m=3.0), "observation.max_range_m"),
])
def test_contract_mismatch_with_the_lidar_names_the_field(tmp_path, contract, lidar, field):
    path = make_mlp_model(tmp_path / "m.onnx", contract)
    with pytest.raises(PolicyError, match=field.replace(".", r"\.")):
        Policy.load(path, lidar)
    Policy.load(path)  # without a lidar to check against, the file itself is fine


def test_matching_mount_is_accepted(tmp_path):
    contract = PolicyContract(observation=ObservationSpec(mount_yaw_deg=180.0))
    pol = Policy.load(make_mlp_model(tmp_path / "m.onnx", contract), LidarSettings(device="x", mount_yaw_deg=-180.0))
    assert pol.contract.observation.mount_yaw_deg == 180.0


def test_input_shape_must_match_the_contract(tmp_path):
    path = make_mlp_model(tmp_path / "m.onnx", in_dim=361)
    with pytest.raises(PolicyError, match="observation.n_bins.*361"):
        Policy.load(path, LIDAR)


def test_output_shape_must_match_the_action_table(tmp_path):
    contract = PolicyContract(actions=ActionTable((0.3, 0.3, 0.3), (1.0, 0.0, -1.0)))
    path = make_mlp_model(tmp_path / "m.onnx", contract, out_dim=5)
    with pytest.raises(PolicyError, match="actions.*3 actions"):
        Policy.load(path, LIDAR)


def test_non_finite_output_is_a_fault_not_a_command(tmp_path):
    pol = Policy.load(make_mlp_model(tmp_path / "m.onnx", nan_weights=True), LIDAR)
    with pytest.raises(NonFiniteOutput, match="non-finite"):
        pol.act(np.full(183, 0.5, dtype=np.float32))


def test_wrong_observation_size_is_refused(tmp_path):
    pol = Policy.load(make_mlp_model(tmp_path / "m.onnx"), LIDAR)
    with pytest.raises(ValueError, match=r"\(183,\)"):
        pol.act(np.zeros(181, dtype=np.float32))


def test_not_a_model_file(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model at all")
    with pytest.raises(PolicyError, match="not a loadable ONNX model"):
        Policy.load(bad, LIDAR)
    with pytest.raises(PolicyError, match="file not found"):
        Policy.load(tmp_path / "absent.onnx", LIDAR)
