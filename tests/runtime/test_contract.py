"""PolicyContract: one serialisable value, round-trips through ONNX-style metadata, names what is wrong."""

import json

import pytest

from runtime.contract import ActionTable, ContractError, ObservationSpec, PolicyContract


def test_round_trip_through_metadata():
    c = PolicyContract(
        observation=ObservationSpec(mount_yaw_deg=180.0, max_range_m=4.0, empty_bin_rule="max"),
        actions=ActionTable((0.2, 0.2, 0.0), (1.0, 0.0, -1.0)),
        decision_rate_hz=10.0,
        lidar_model="A2M8",
        goal_radius_m=0.25,
    )
    md = c.to_metadata(extra={"training": {"preset": "paper", "seed": 3}})
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in md.items())
    assert json.loads(md["lidarpilot.training"]) == {"preset": "paper", "seed": 3}
    assert PolicyContract.from_metadata(md) == c
    assert PolicyContract.from_json(c.to_json()) == c


def test_missing_key_is_named():
    md = PolicyContract().to_metadata()
    del md["lidarpilot.actions"]
    with pytest.raises(ContractError, match="lidarpilot.actions"):
        PolicyContract.from_metadata(md)
    with pytest.raises(ContractError, match="missing the contract"):
        PolicyContract.from_metadata({})


def test_missing_field_is_named():
    md = PolicyContract().to_metadata()
    obs = json.loads(md["lidarpilot.observation"])
    del obs["max_range_m"]
    md["lidarpilot.observation"] = json.dumps(obs)
    with pytest.raises(ContractError, match="observation.max_range_m"):
        PolicyContract.from_metadata(md)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"n_bins": 1}, "n_bins"),
        ({"min_range_m": 4.0, "max_range_m": 3.5}, "min_range_m"),
        ({"empty_bin_rule": "zero"}, "empty_bin_rule"),
        ({"fov_deg": 0.0}, "fov_deg"),
    ],
)
def test_invalid_spec_names_field(kwargs, field):
    with pytest.raises(ContractError, match=field):
        ObservationSpec(**kwargs)


def test_bad_version_and_json():
    md = PolicyContract().to_metadata()
    with pytest.raises(ContractError, match="contract_version"):
        PolicyContract.from_metadata({**md, "lidarpilot.contract_version": "99"})
    with pytest.raises(ContractError, match="JSON"):
        PolicyContract.from_metadata({**md, "lidarpilot.observation": "{not json"})


def test_action_table():
    t = ActionTable()
    assert t.n == 5 and t.command(0) == (0.3, 1.5) and t.command(4) == (0.3, -1.5)
    with pytest.raises(ContractError):
        ActionTable((0.3,), (1.0, 2.0))
