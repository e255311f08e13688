"""The DQN: network shape and init, TD target, Polyak update, n-step returns, determinism, checkpoints."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from training.dqn import Batch, DQNAgent, NStepAccumulator, QNetwork, ReplayBuffer, linear_schedule
from training.presets import PRESETS, get_preset
from training.train import load_checkpoint, train

ROOT = Path(__file__).resolve().parents[2]

# A tiny budget: ~1,000 env steps, a few hundred gradient steps, 2-episode evaluations.
TINY = dict(learning_starts=100, buffer_size=2_000, eval_interval_steps=250, eval_episodes=2,
            checkpoint_interval_steps=250, exploration_steps=300, num_envs=2, max_episode_steps=40,
            batch_size=32, train_frequency=1)


def test_network_is_the_papers():
    net = QNetwork()
    linears = [m for m in net.net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(183, 124), (124, 124), (124, 5)]
    assert all(isinstance(m, torch.nn.ReLU) for m in list(net.net)[1:-1:2])
    for m in linears:
        assert torch.count_nonzero(m.bias) == 0
    # He normal: std = sqrt(2 / fan_in) (averaged over seeds to keep the check tight)
    stds = []
    for s in range(5):
        torch.manual_seed(s)
        stds.append(QNetwork().net[0].weight.std().item())
    assert np.mean(stds) == pytest.approx(np.sqrt(2 / 183), rel=0.03)


def _batch(n=6, terminated=None, discounts=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.rand(n, 183, generator=g), actions=torch.randint(0, 5, (n,), generator=g),
        rewards=torch.randn(n, generator=g), next_obs=torch.rand(n, 183, generator=g),
        terminated=torch.tensor(terminated if terminated is not None else [0.0] * n),
        discounts=torch.tensor(discounts if discounts is not None else [0.99] * n),
    )


def _table_net(columns):
    """A Q-network that is a lookup table: one-hot state i -> Q-values columns[i]."""
    net = torch.nn.Linear(len(columns), len(columns[0]), bias=False)
    with torch.no_grad():
        net.weight.copy_(torch.tensor(columns, dtype=torch.float32).T)
    return net


def test_td_target_on_a_hand_computed_batch():
    # two next states; Q-values by hand: the target net and the online net disagree on the best action
    target = _table_net([[1.0, 5.0, 3.0], [2.0, 0.0, 4.0]])
    online = _table_net([[9.0, 0.0, 0.0], [0.0, 6.0, 0.0]])
    s0, s1 = [1.0, 0.0], [0.0, 1.0]
    b = Batch(obs=torch.zeros(3, 2), actions=torch.zeros(3, dtype=torch.int64),
              rewards=torch.tensor([1.0, -2.0, 0.5]), next_obs=torch.tensor([s0, s1, s0]),
              terminated=torch.tensor([0.0, 0.0, 1.0]), discounts=torch.tensor([0.9, 0.5, 0.81]))
    for name, expect in [("paper", [1 + 0.9 * 5, -2 + 0.5 * 4, 0.5]),  # max of the target net
                         ("fast", [1 + 0.9 * 1, -2 + 0.5 * 0, 0.5])]:  # target net at the online argmax
        agent = DQNAgent(get_preset(name), 2, 3, seed=0)
        agent.q, agent.target = online, target
        torch.testing.assert_close(agent.td_target(b), torch.tensor(expect))  # 3rd: terminal, no bootstrap


def test_polyak_update_moves_target_by_tau():
    agent = DQNAgent(get_preset("paper", tau=0.1), 183, 5, seed=0)
    with torch.no_grad():
        for p in agent.q.parameters():
            p.add_(1.0)
    before_t = [p.clone() for p in agent.target.parameters()]
    online = [p.clone() for p in agent.q.parameters()]
    agent.soft_update()
    for t0, o, t1 in zip(before_t, online, agent.target.parameters()):
        torch.testing.assert_close(t1, 0.1 * o + 0.9 * t0)


def test_update_reduces_td_error_on_a_fixed_batch():
    agent = DQNAgent(get_preset("paper", learning_rate=1e-3), 183, 5, seed=0)
    b = _batch(n=32, terminated=[1.0] * 32)  # y = r: a plain regression
    losses = [agent.update(b)["loss"] for _ in range(200)]
    assert losses[-1] < 0.1 * losses[0]


def test_n_step_returns_and_flush_at_episode_end():
    acc = NStepAccumulator(3, 0.5)
    o = [np.full(2, i, np.float32) for i in range(6)]
    out = []
    out += acc.push(o[0], 0, 1.0, o[1], False, False)
    out += acc.push(o[1], 1, 2.0, o[2], False, False)
    assert out == []
    out += acc.push(o[2], 2, 4.0, o[3], False, False)
    assert len(out) == 1
    obs, a, ret, nxt, term, disc = out[0]
    assert a == 0 and ret == pytest.approx(1 + 0.5 * 2 + 0.25 * 4) and disc == pytest.approx(0.125)
    np.testing.assert_array_equal(nxt, o[3])
    out = acc.push(o[3], 3, 8.0, o[4], True, True)  # collision: the 3 pending transitions all end here
    assert [t[1] for t in out] == [1, 2, 3]
    assert [t[2] for t in out] == pytest.approx([2 + 0.5 * 4 + 0.25 * 8, 4 + 0.5 * 8, 8])
    assert [t[5] for t in out] == pytest.approx([0.125, 0.25, 0.5])
    assert all(t[4] for t in out)
    assert acc.push(o[4], 4, 1.0, o[5], False, False) == []  # fresh episode
    one = NStepAccumulator(1, 0.99)
    (t,) = one.push(o[0], 4, 3.0, o[1], False, False)
    assert t[2] == 3.0 and t[5] == pytest.approx(0.99)


def test_replay_buffer_wraps_and_round_trips():
    rb = ReplayBuffer(4, 3)
    for i in range(6):
        rb.add(np.full(3, i, np.float32), i % 5, float(i), np.full(3, i + 1, np.float32), i == 5, 0.99)
    assert len(rb) == 4 and rb.pos == 2
    assert sorted(rb.rewards.tolist()) == [2.0, 3.0, 4.0, 5.0]
    b = rb.sample(16, np.random.default_rng(0))
    assert torch.all(b.next_obs[:, 0] == b.obs[:, 0] + 1)
    rb2 = ReplayBuffer(4, 3)
    rb2.load_state_dict(rb.state_dict())
    np.testing.assert_array_equal(rb2.obs, rb.obs)
    assert rb2.pos == rb.pos and len(rb2) == 4


def test_linear_schedule():
    assert linear_schedule(1.0, 0.1, 10, 0) == 1.0
    assert linear_schedule(1.0, 0.1, 10, 5) == pytest.approx(0.55)
    assert linear_schedule(1.0, 0.1, 10, 50) == pytest.approx(0.1)


def test_presets_are_documented_and_paper_is_first():
    assert next(iter(PRESETS)) == "paper"
    paper = get_preset("paper")
    assert (paper.learning_rate, paper.batch_size, paper.gamma, paper.hidden_sizes) == (1e-4, 32, 0.99, (124, 124))
    assert (paper.goal_radius_m, paper.reward_goal, paper.reward_collision, paper.max_episode_steps) == \
        (0.2, 200.0, -200.0, 200)
    assert not paper.double_dqn and paper.loss == "mse" and paper.n_step == 1
    assert paper.dr_wheel_slip == 0 and paper.dr_mount_yaw_error_deg == 0
    src = (ROOT / "training" / "presets.py").read_text()
    for cls in PRESETS.values():
        for name in cls.__dataclass_fields__:
            # every field of every preset class that sets it carries a docstring right below it
            if f"    {name}:" in src:
                i = src.index(f"    {name}:")
                assert '"""' in src[i:i + 400].split("\n")[1], f"{name} has no docstring"


@pytest.mark.timeout(120)
def test_same_seed_gives_the_same_weights(tmp_path):
    preset = get_preset("fast", **TINY)
    r1 = train(preset, "paper", 500, 3, tmp_path / "a", progress=False)
    r2 = train(preset, "paper", 500, 3, tmp_path / "b", progress=False)
    assert r1.steps == r2.steps == 500
    a, b = load_checkpoint(tmp_path / "a" / "last.pt"), load_checkpoint(tmp_path / "b" / "last.pt")
    assert a["agent"]["gradient_steps"] > 300
    for k, v in a["agent"]["q"].items():
        assert torch.equal(v, b["agent"]["q"][k]), k
    assert (tmp_path / "a" / "episodes.csv").read_text().splitlines()[1:] != []
    # wall-clock columns differ; everything else in the episode log is identical
    def strip(p):
        return [",".join(c for j, c in enumerate(line.split(",")) if j != 2)
                for line in (p / "episodes.csv").read_text().splitlines()]
    assert strip(tmp_path / "a") == strip(tmp_path / "b")
    r3 = train(preset, "paper", 300, 4, tmp_path / "c", progress=False, keep_checkpoints=True)
    c = load_checkpoint(tmp_path / "c" / "last.pt")
    assert not torch.equal(c["agent"]["q"]["net.0.weight"], a["agent"]["q"]["net.0.weight"])
    assert r3.best_step > 0 and (tmp_path / "c" / "best.pt").exists()
    # keep_checkpoints: one snapshot per evaluation, best.pt among them
    eval_steps = {int(line.split(",")[0]) for line in (tmp_path / "c" / "eval.csv").read_text().splitlines()[1:]}
    kept = {int(f.stem.split("-")[1]) for f in (tmp_path / "c" / "evals").glob("step-*.pt")}
    assert kept == eval_steps and r3.best_step in kept
    best, same = (load_checkpoint(tmp_path / "c" / n) for n in ("best.pt", f"evals/step-{r3.best_step}.pt"))
    assert all(torch.equal(v, same["q"][k]) for k, v in best["q"].items())
    assert not (tmp_path / "a" / "evals").exists()


@pytest.mark.timeout(120)
def test_resume_continues_from_the_checkpoint(tmp_path):
    preset = get_preset("paper", **TINY)
    train(preset, "paper", 300, 0, tmp_path / "r", progress=False)
    with pytest.raises(FileExistsError):
        train(preset, "paper", 300, 0, tmp_path / "r", progress=False)
    before = load_checkpoint(tmp_path / "r" / "last.pt")
    res = train(get_preset("fast"), "random", 600, 9, tmp_path / "r", resume=True, progress=False)
    after = load_checkpoint(tmp_path / "r" / "last.pt")
    assert res.steps == after["step"] == 600
    assert after["preset"]["name"] == "paper" and after["world"] == "paper" and after["seed"] == 0
    assert after["agent"]["gradient_steps"] > before["agent"]["gradient_steps"]
    steps = [int(line.split(",")[1]) for line in (tmp_path / "r" / "episodes.csv").read_text().splitlines()[1:]]
    assert steps == sorted(steps) and steps[-1] <= 600


@pytest.mark.timeout(120)
def test_resume_with_overrides_changes_those_fields_and_the_optimizer_rate(tmp_path):
    train(get_preset("paper", **TINY), "paper", 300, 0, tmp_path / "r", progress=False)
    train(get_preset("paper"), "paper", 500, 0, tmp_path / "r", resume=True, progress=False,
          resume_overrides={"learning_rate": 2.5e-5})
    after = load_checkpoint(tmp_path / "r" / "last.pt")
    assert after["preset"]["learning_rate"] == 2.5e-5
    assert after["preset"]["batch_size"] == TINY.get("batch_size", after["preset"]["batch_size"])  # the rest kept
    assert all(g["lr"] == 2.5e-5 for g in after["agent"]["optimizer"]["param_groups"])


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.timeout(600)
def test_ctrl_c_saves_a_checkpoint(tmp_path):
    """SIGINT mid-run: exit 130 with last.pt and replay.pt.

    The child starts with SIGINT ignored, as every job a non-interactive shell starts in the background
    does (`make test &`, nohup, CI runners): Python then installs no KeyboardInterrupt handler, so
    `lidarpilot train` must install its own (and the loop must not lose the signal in pymunk's callbacks:
    next test). The test waits for an explicit sign that the training loop runs (its first logged
    episode) and only bounds each wait generously: nothing here is timed."""
    out = tmp_path / "int"
    log = tmp_path / "train.log"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-c", "import sys; from training.cli import train_command; "
           "sys.exit(train_command(sys.argv[1:]))", "--preset", "paper", "--steps", "10000000",
           "--out", str(out), "--no-progress", "--set", "learning_starts=100", "--set", "buffer_size=2000",
           "--set", "max_episode_steps=20"]
    with log.open("wb") as f:  # a file, not a pipe nobody reads while the child runs
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT,
                                preexec_fn=_ignore_sigint)
    try:
        ep, deadline = out / "episodes.csv", time.monotonic() + 450
        while not (ep.exists() and len(ep.read_text().splitlines()) > 1):  # header + one episode
            assert proc.poll() is None, f"train exited {proc.returncode} early:\n{log.read_text()[-2000:]}"
            assert time.monotonic() < deadline, f"no episode logged yet:\n{log.read_text()[-2000:]}"
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            pytest.fail(f"no exit within 120 s of SIGINT:\n{log.read_text()[-2000:]}")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, log.read_text()[-2000:]
    ck = load_checkpoint(out / "last.pt")
    assert 0 < ck["step"] < 10_000_000
    assert (out / "replay.pt").exists()


@pytest.mark.timeout(300)
def test_a_signal_inside_a_physics_callback_still_stops_the_run(tmp_path, monkeypatch):
    """Most of a step is spent in pymunk, whose cffi callbacks print and drop any exception raised in
    them: a KeyboardInterrupt raised there by Python's default SIGINT handler was lost and the run went
    on (one cause of test_ctrl_c_saves_a_checkpoint's time-outs). The loop must stop all the same."""
    import pymunk.contact_point_set as cps

    original = cps.ContactPointSet._from_cp.__func__
    calls = [0]

    def from_cp(cls, points):  # called inside pymunk's shape-query callback, ~30 times per env step
        calls[0] += 1
        if calls[0] == 2_000:  # well inside the training loop
            signal.raise_signal(signal.SIGINT)  # the handler runs here, inside the callback
        return original(cls, points)

    monkeypatch.setattr(cps.ContactPointSet, "_from_cp", classmethod(from_cp))
    res = train(get_preset("paper", **TINY), "paper", 3_000, 0, tmp_path / "r", progress=False)
    assert calls[0] >= 2_000 and res.interrupted and res.steps < 3_000
    assert load_checkpoint(tmp_path / "r" / "last.pt")["step"] == res.steps


def test_margin_loss_ranks_the_demonstrators_action_first_by_the_margin():
    preset = get_preset("dqfd", learning_rate=1e-3)
    agent = DQNAgent(preset, 183, 5, seed=0)
    rng = np.random.default_rng(0)
    obs = rng.random((64, 183), dtype=np.float32)
    teacher = (obs[:, 0] * 5).astype(np.int64).clip(0, 4)  # a deterministic function of the observation
    demo = Batch(torch.from_numpy(obs), torch.from_numpy(teacher), torch.zeros(64), torch.from_numpy(obs),
                 torch.ones(64), torch.full((64,), 0.99))  # terminal, zero reward: TD pulls Q(s, a_E) to 0
    before = agent.q(demo.obs).argmax(1)
    assert (before == demo.actions).float().mean() < 0.6
    for _ in range(400):
        info = agent.update(None, demo)
    with torch.no_grad():
        q = agent.q(demo.obs)
    assert torch.equal(q.argmax(1), demo.actions)
    others = q.masked_fill(torch.nn.functional.one_hot(demo.actions, 5).bool(), -np.inf).max(1).values
    gap = q.gather(1, demo.actions[:, None]).squeeze(1) - others
    assert float(gap.min()) >= 0.9 * preset.demo_margin and info["margin_loss"] < 0.02
    # without demonstrations the update is the plain TD step: no margin term
    assert agent.update(demo)["margin_loss"] == 0.0


def test_dqfd_preset_validates_its_fields():
    with pytest.raises(ValueError, match="demo_policy"):
        get_preset("dqfd", demo_policy="teleop")
    with pytest.raises(ValueError, match="demo_batch_fraction"):
        get_preset("dqfd", demo_batch_fraction=1.0)
    assert get_preset("paper").demo_policy == "" and get_preset("fast").demo_steps == 0  # off unless asked


@pytest.mark.timeout(120)
def test_dqfd_is_seeded_and_starts_from_the_teacher(tmp_path):
    from training.baselines import DWAPolicy
    from training.demos import collect_demonstrations
    from training.env import contract_from_preset

    tiny = dict(TINY, demo_steps=600, demo_pretrain_updates=300, learning_starts=50)
    preset = get_preset("dqfd", **tiny)
    demos, summary = collect_demonstrations(preset, "paper", 5)
    again, _ = collect_demonstrations(preset, "paper", 5)
    assert len(demos) >= 590 and summary["episodes"] >= 10 and summary["goals_per_episode"] > 0.2
    assert np.array_equal(demos.obs, again.obs) and np.array_equal(demos.actions, again.actions)
    dwa = DWAPolicy(contract_from_preset(preset))
    assert all(dwa.act(demos.obs[i])[0] == demos.actions[i] for i in range(0, 600, 37))  # the teacher's actions

    r1 = train(preset, "paper", 300, 5, tmp_path / "a", progress=False)
    r2 = train(preset, "paper", 300, 5, tmp_path / "b", progress=False)
    assert r1.steps == r2.steps == 300
    a, b = load_checkpoint(tmp_path / "a" / "last.pt"), load_checkpoint(tmp_path / "b" / "last.pt")
    assert a["agent"]["gradient_steps"] >= 300 + 250  # pre-training, then one per env step after learning_starts
    for k, v in a["agent"]["q"].items():
        assert torch.equal(v, b["agent"]["q"][k]), k
    # after pre-training the network mostly does what the teacher did on its demonstrations
    q = QNetwork(183, 5, preset.hidden_sizes)
    q.load_state_dict(a["agent"]["q"])
    with torch.no_grad():
        agree = (q(torch.from_numpy(demos.obs[: len(demos)])).argmax(1).numpy() == demos.actions[: len(demos)])
    assert agree.mean() > 0.5  # chance is 0.2


@pytest.mark.parametrize("text, value", [("false", False), ("False", False), ("0", False), ("no", False),
                                         ("off", False), ("true", True), ("True", True), ("1", True),
                                         ("yes", True), ("on", True)])
def test_set_parses_booleans(text, value):
    from training.presets import parse_override, preset_from_dict

    bool_fields = [f for f, v in get_preset("paper").to_dict().items() if isinstance(v, bool)]
    assert "double_dqn" in bool_fields
    for name in PRESETS:
        for field in bool_fields:
            key, raw = parse_override(f"{field}={text}")
            assert getattr(get_preset(name, **{key: raw}), field) is value, (name, field, text)
            # --resume --set goes through preset_from_dict
            d = {**get_preset(name).to_dict(), key: raw}
            assert getattr(preset_from_dict(d), field) is value, (name, field, text)


def test_set_rejects_a_malformed_boolean_naming_the_field(capsys):
    from training.cli import train_command
    from training.presets import parse_override

    with pytest.raises(ValueError, match="double_dqn.*maybe"):
        get_preset("fast", **dict([parse_override("double_dqn=maybe")]))
    with pytest.raises(ValueError, match="double_dqn"):
        get_preset("fast", double_dqn=2)
    with pytest.raises(SystemExit) as e:
        train_command(["--preset", "fast", "--out", "unused", "--set", "double_dqn=maybe"])
    assert e.value.code == 2 and "double_dqn" in capsys.readouterr().err


@pytest.mark.parametrize("override, field", [("learning_rate=fast", "learning_rate"), ("batch_size=3.5", "batch_size"),
                                             ("batch_size=true", "batch_size"), ("hidden_sizes=64", "hidden_sizes"),
                                             ("learning_rate=True", "learning_rate")])
def test_set_rejects_a_value_of_the_wrong_type_naming_the_field(override, field):
    from training.presets import parse_override

    with pytest.raises(ValueError, match=f"preset.{field} must be"):
        get_preset("fast", **dict([parse_override(override)]))
    assert get_preset("fast", **dict([parse_override("learning_rate=1")])).learning_rate == 1.0  # an int is a number
