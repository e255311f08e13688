"""Action tables beyond the paper's: any size round-trips through export, the ONNX metadata and runtime.policy;
the daemon, the supervisor and the shield handle any table (a v = 0 rotation is never refused by a forward corridor
check, a stop action is a stop), with real onnxruntime models of 9- and 15-action tables in the daemon's
in-process loop."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from runtime.config import SupervisorSettings
from runtime.contract import ActionTable, PolicyContract
from runtime.policy import Policy
from tests.policy_models import _gemm_relu_graph, _save
from tests.runtime.test_daemon_inprocess import PERIOD, RING, Rig, scan
from training.dqn import QNetwork
from training.env import LidarNavEnv, contract_from_preset
from training.evaluate import shielded_action
from training.export import export_network
from training.presets import ACTION_TABLES, PaperPreset, get_preset

INDOOR = get_preset("indoor")
TABLE15 = ActionTable(*ACTION_TABLES["indoor15"])
"""v 0.3 / 0.15 / 0 x the paper's five turn rates (a model of it drives the daemon below)."""


def test_the_paper_preset_is_unchanged_and_indoor_adds_rotation_slow_and_stop():
    paper = get_preset("paper")
    assert paper == PaperPreset() and paper.v_m_s == (0.3,) * 5 and paper.omega_rad_s == (1.5, 0.75, 0.0, -0.75, -1.5)
    table = set(zip(INDOOR.v_m_s, INDOOR.omega_rad_s))
    assert (0.0, 0.0) in table  # a stop
    assert {(0.0, 1.5), (0.0, -1.5)} <= table  # rotation in place, both ways
    assert any(0.0 < v < 0.3 for v, _ in table)  # a slower speed
    assert set(zip(paper.v_m_s, paper.omega_rad_s)) <= table
    assert INDOOR.hidden_sizes == paper.hidden_sizes  # the same network apart from the output size
    assert (INDOOR.v_m_s, INDOOR.omega_rad_s) == ACTION_TABLES["indoor10"] and INDOOR.demo_policy == "dwa2"
    for v, w in ACTION_TABLES.values():
        assert len(v) == len(w) and max(v) <= 0.5 and max(map(abs, w)) <= 2.0  # the supervisor's default limits


@pytest.mark.parametrize("name", ["indoor10", "indoor15"])
def test_any_table_round_trips_through_export_metadata_and_the_runtime_loader(name, tmp_path):
    v, w = ACTION_TABLES[name]
    preset = get_preset("indoor", v_m_s=v, omega_rad_s=w)
    contract = contract_from_preset(preset)
    torch.manual_seed(0)
    net = QNetwork(contract.observation.obs_size, contract.actions.n, preset.hidden_sizes)
    out = tmp_path / f"{name}.onnx"
    export_network(net, contract, out, n_compare=20)
    md = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert json.loads(md["lidarpilot.actions"]) == {"v_m_s": list(v), "omega_rad_s": list(w)}
    policy = Policy.load(out)
    assert policy.contract.actions == ActionTable(v_m_s=v, omega_rad_s=w)
    obs = np.zeros(contract.observation.obs_size, np.float32)
    action, q = policy.act(obs)
    assert q.shape == (len(v),) and 0 <= action < len(v)
    assert LidarNavEnv("paper", preset).action_space.n == len(v)


def constant_model(path, table: ActionTable, ranking: list[int]):
    """A real ONNX model whose Q-values are fixed: the actions of `ranking` best first, the rest below."""
    n_in = PolicyContract().observation.obs_size
    b = np.zeros(table.n)
    for k, a in enumerate(ranking):
        b[a] = float(len(ranking) - k)
    return _save(_gemm_relu_graph([(np.zeros((table.n, n_in)), b)], n_in, table.n), path,
                 PolicyContract(actions=table).to_metadata())


def index(table: ActionTable, v: float, w: float) -> int:
    return next(i for i in range(table.n) if table.command(i) == (v, w))


@pytest.fixture()
def models15(tmp_path):
    t = TABLE15
    return {
        "forward": constant_model(tmp_path / "f.onnx", t, [index(t, 0.3, 0.0)]),
        "rotate": constant_model(tmp_path / "r.onnx", t, [index(t, 0.0, 1.5)]),
        "stop": constant_model(tmp_path / "s.onnx", t, [index(t, 0.0, 0.0)]),
        "forward_then_rotate": constant_model(tmp_path / "fr.onnx", t, [index(t, 0.3, 0.0), index(t, 0.0, -1.5)]),
    }


def drive_forward(rig: Rig, n: int = 4) -> None:
    for _ in range(n):
        cmd = rig.decide()
    assert cmd[:3] == ("velocity", 0.3, 0.0)


def front_wall(rig: Rig, r_m: float = 0.30):
    """Returns r_m away across the whole front half: every forward command's corridor, bent or not, is blocked."""
    return scan(rig.clock() + PERIOD, [(r_m * np.cos(a), r_m * np.sin(a)) for a in np.radians(np.arange(-90, 91, 5))])


def test_a_rotation_in_place_is_not_refused_by_the_forward_corridor_after_driving(models15):
    """Driving at 0.3 m/s, a wall 0.30 m ahead (inside the forward stopping distance): the 15-action model's
    rotation in place goes out as (0, omega) at once; ramped, it would be a slow forward turn, refused."""
    rig = Rig(models15["forward"]).start()
    drive_forward(rig)
    rig.policy.policy = Policy.load(models15["rotate"], rig.cfg.lidar)
    kind, v, w, _ = rig.decide(front_wall(rig))
    assert (kind, v) == ("velocity", 0.0) and w > 0 and rig.reason is None
    # the same wall with the forward action (no shield to pick another) is refused: the corridor check holds
    rig2 = Rig(models15["forward"], supervisor={"shield": False}).start()
    drive_forward(rig2)
    assert rig2.decide(front_wall(rig2))[0] == "stop" and rig2.reason == "too_close"


def test_a_stop_action_is_a_stop(models15):
    rig = Rig(models15["forward"]).start()
    drive_forward(rig)
    rig.policy.policy = Policy.load(models15["stop"], rig.cfg.lidar)
    assert rig.decide()[:3] == ("velocity", 0.0, 0.0)  # zero at once, not ramped down
    assert rig.reason is None and rig.report()["stops_by_reason"] == {}
    assert rig.decide(scan(rig.clock() + PERIOD, RING))[:3] == ("velocity", 0.0, 0.0)  # blocked all round: still fine


def test_the_shield_turns_in_place_when_forward_is_blocked(models15):
    rig = Rig(models15["forward_then_rotate"]).start()
    drive_forward(rig)
    kind, v, w, _ = rig.decide(front_wall(rig))
    assert (kind, v) == ("velocity", 0.0) and w < 0
    assert rig.report()["shield_overrides"] == 1 and rig.reason is None


def test_a_nine_action_model_drives_through_the_daemon(tmp_path):
    v, w = ACTION_TABLES["grid9"]
    t = ActionTable(v_m_s=v, omega_rad_s=w)
    rig = Rig(constant_model(tmp_path / "n.onnx", t, [index(t, 0.15, -1.5)])).start()
    cmds = [rig.decide() for _ in range(3)]
    assert all(c[0] == "velocity" for c in cmds) and cmds[-1][1:3] == (0.15, -1.5)


def test_the_simulated_shield_never_refuses_an_in_place_action():
    """evaluate --shield's rule on a revolution blocked all round: every v = 0 action is clear, any v > 0 is not."""
    from runtime.lidar.revolution import Revolution

    angles = np.arange(0.0, 360.0, 1.0)
    rev = Revolution(angles, np.full(angles.size, 250.0), np.full(angles.size, 15, np.int16),
                     np.linspace(0.0, 0.125, angles.size), 0.125)
    settings = SupervisorSettings()
    for a in range(TABLE15.n):
        scores = np.zeros(TABLE15.n)
        chosen = shielded_action(rev, a, scores, TABLE15, settings, mount_yaw_deg=0.0)
        if TABLE15.v_m_s[a] == 0.0:
            assert chosen == a
        else:
            assert chosen is not None and TABLE15.v_m_s[chosen] == 0.0
