"""`lidarpilot evaluate --suite indoor`: the paired test's statistics on constructed data, a tiny suite end to end
through the CLI (a real onnxruntime model and the baselines on the same episodes), and its bad input."""

from __future__ import annotations

import json

import pytest

from runtime.contract import ActionTable, PolicyContract
from tests.policy_models import make_goal_seeking_model
from training.cli import evaluate_command
from training.evaluate import EpisodeResult
from training.suite import (
    SUITE_WORLD_SEED_BASE,
    SUITES,
    comparisons,
    mcnemar_exact,
    paired_success,
    world_spec,
)


def _ep(seed: int, outcome: str, world: str = "w") -> EpisodeResult:
    return EpisodeResult(seed=seed, outcome=outcome, steps=10, path_length_m=1.0, start_goal_distance_m=1.0,
                         world=world, start=(0.0, 0.0, 0.0), goal=(1.0, 0.0))


def test_mcnemar_exact_on_hand_computed_counts():
    # 10 episodes only A succeeded in, 2 only B: 2 * P(X <= 2), X ~ Bin(12, 1/2) = 2 * (1 + 12 + 66) / 4096
    assert mcnemar_exact(10, 2) == pytest.approx(158 / 4096)
    assert mcnemar_exact(2, 10) == mcnemar_exact(10, 2)  # two-sided: the order does not matter
    assert mcnemar_exact(5, 0) == pytest.approx(2 / 32)  # 5 to 0 is not yet beyond p = 0.05
    assert mcnemar_exact(6, 0) == pytest.approx(2 / 64)  # 6 to 0 is
    assert mcnemar_exact(0, 0) == 1.0 and mcnemar_exact(3, 3) == 1.0  # capped at 1
    with pytest.raises(ValueError):
        mcnemar_exact(-1, 2)


def test_paired_success_counts_only_the_discordant_episodes():
    a = [_ep(0, "success"), _ep(1, "success"), _ep(2, "collision"), _ep(3, "success"), _ep(4, "timeout")]
    b = [_ep(0, "success"), _ep(1, "collision"), _ep(2, "success"), _ep(3, "timeout"), _ep(4, "timeout")]
    p = paired_success(a, b)
    assert (p.episodes, p.success_a, p.success_b, p.only_a, p.only_b) == (5, 3, 2, 2, 1)
    assert p.difference == pytest.approx(0.2)
    assert p.p_value == pytest.approx(mcnemar_exact(2, 1)) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="do not pair up"):
        paired_success(a, b[:4])
    with pytest.raises(ValueError, match="pairs with"):
        paired_success(a, [_ep(i + 1, "success") for i in range(5)])


def test_comparisons_pool_the_suite_over_families():
    results = {"m": {"f": [_ep(i, "success", "f") for i in range(6)], "g": [_ep(0, "success", "g")]},
               "dwa2": {"f": [_ep(i, "collision", "f") for i in range(6)], "g": [_ep(0, "success", "g")]}}
    per = comparisons(results, "m")["dwa2"]
    assert (per["f"].only_a, per["g"].only_a, per["suite"].only_a, per["suite"].episodes) == (6, 0, 6, 7)
    assert per["suite"].p_value == pytest.approx(2 / 64)


def test_world_specs_are_unseen_and_pair_up():
    assert world_spec("paper", 3) == "paper"
    assert world_spec("maze", 3) == f"maze:{SUITE_WORLD_SEED_BASE + 3}"
    assert SUITE_WORLD_SEED_BASE >= 2**32  # above every seed training draws
    assert SUITES["indoor"][:2] == ("paper", "random")


@pytest.fixture(scope="module")
def nine_action_model(tmp_path_factory):
    """A real ONNX model of a 9-action table (v in {0.3, 0.15, 0} x omega in {1.5, 0, -1.5})."""
    table = ActionTable(v_m_s=(0.3,) * 3 + (0.15,) * 3 + (0.0,) * 3, omega_rad_s=(1.5, 0.0, -1.5) * 3)
    return make_goal_seeking_model(tmp_path_factory.mktemp("m") / "nine.onnx", PolicyContract(actions=table))


def test_a_tiny_suite_end_to_end(nine_action_model, tmp_path, capsys):
    out = tmp_path / "suite.json"
    families = ["paper", "random"]
    rc = evaluate_command(["--suite", "indoor", "--model", str(nine_action_model), "--shield", "--baseline", "dwa",
                           "--episodes", "2", "--seed", "7", "--families", ",".join(families), "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "model + shield" in text and "McNemar" in text and "dwa" in text
    d = json.loads(out.read_text())
    assert d["families"] == families and d["episodes"] == 2 and d["actions"]["v_m_s"][-1] == 0.0
    assert set(d["metrics"]) == {"model + shield", "dwa"}
    for name in d["metrics"]:
        for f in families:
            m = d["metrics"][name][f]
            assert m["episodes"] == 2
            total = m["success_rate"] + m["collision_rate"] + m["collision_mover_rate"] + m["timeout_rate"]
            assert total == pytest.approx(1.0)
    # the same episodes for both: same seeds, same worlds, same starts and goals
    for f in families:
        mine, theirs = d["per_episode"]["model + shield"][f], d["per_episode"]["dwa"][f]
        assert [(e["seed"], e["world"], e["start"], e["goal"]) for e in mine] == \
            [(e["seed"], e["world"], e["start"], e["goal"]) for e in theirs]
        assert [e["seed"] for e in mine] == [7, 8]
    assert d["per_episode"]["dwa"]["random"][0]["world"] == f"random:{SUITE_WORLD_SEED_BASE + 7}"
    paired = d["paired"]["dwa"]
    assert set(paired) == {*families, "suite"} and paired["suite"]["episodes"] == 4
    assert all(0.0 <= p["p_value"] <= 1.0 for p in paired.values())


@pytest.mark.parametrize("argv, needle", [
    (["--families", "paper,nowhere"], "nowhere"),
    (["--seed", "1.5"], "--seed"),
    (["--episodes", "0"], "--episodes"),
    (["--episodes", "-3"], "--episodes"),
])
def test_bad_suite_input_is_a_one_line_error_exit_2(argv, needle, capsys):
    with pytest.raises(SystemExit) as e:
        evaluate_command(["--suite", "indoor", "--baseline", "dwa", *argv])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert needle in err[-1] and "Traceback" not in "\n".join(err)


def test_a_suite_needs_a_controller(capsys):
    with pytest.raises(SystemExit) as e:
        evaluate_command(["--suite", "indoor", "--episodes", "1"])
    assert e.value.code == 2 and "--baseline" in capsys.readouterr().err


def test_a_bad_model_file_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    assert evaluate_command(["--suite", "indoor", "--model", str(bad), "--families", "paper"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.onnx" in err[0]


def test_every_family_of_the_suite_runs(tmp_path, capsys):
    out = tmp_path / "all.json"
    assert evaluate_command(["--suite", "indoor", "--baseline", "dwa", "--episodes", "1", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["families"] == list(SUITES["indoor"])
    for f in SUITES["indoor"][2:]:  # the indoor families: a world of the family, its path over the grid's
        (e,) = d["per_episode"]["dwa"][f]
        assert e["world"] == world_spec(f, 0) and e["shortest_path_m"] > 0
        assert d["metrics"]["dwa"][f]["path_ratio_basis"] in ("grid shortest path", None)  # None: no success
    table = capsys.readouterr().out
    assert all(f in table for f in SUITES["indoor"])
