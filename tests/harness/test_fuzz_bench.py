"""`lidarpilot bench fuzz` (harness/bench/fuzz.py): its accounting and its exit codes."""

from __future__ import annotations

import numpy as np

from harness.bench.fuzz import main, run_target, signature
from harness.fuzz.targets import Target


def _check(case: int) -> None:
    if case == 1:
        raise KeyError("documented")
    if case == 2:
        raise ZeroDivisionError(f"case {case}")
    assert case != 3, "a broken property"


def test_outcomes_are_counted_by_kind():
    target = Target("t", "", (KeyError,), lambda rng: int(rng.integers(4)), _check)
    res = run_target(target, 400, seed=0, index=0)
    rng = np.random.default_rng([0, 0])  # the Generator run_target draws from, drawn the same way
    draws = np.array([int(rng.integers(4)) for _ in range(400)])
    assert res.cases == 400 and res.outcomes["ok"] == np.sum(draws == 0)
    assert res.outcomes["KeyError"] == np.sum(draws == 1)
    assert res.n_undocumented == np.sum(draws >= 2)
    kinds = sorted(sig.split(" at ")[0] for sig in res.undocumented)
    assert kinds == ["AssertionError", "ZeroDivisionError"]
    first_i, text, case = res.examples[next(s for s in res.undocumented if s.startswith("ZeroDivisionError"))]
    assert draws[first_i] == 2 and text == "ZeroDivisionError: case 2" and case == "2"


def test_signature_blanks_numbers_and_names_the_place():
    try:
        _check(2)
    except ZeroDivisionError as e:
        assert signature(e).startswith("ZeroDivisionError at harness/test_fuzz_bench.py:")
        assert signature(e).endswith(": case #")


def test_a_small_run_of_every_target_is_clean(capsys):
    assert main(["--cases", "27", "--seed", "3", "--targets", "lidar_decoder,observation,kobuki,world,contract"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[-1].startswith("fuzz: 27 cases, 0 undocumented exceptions")


def test_bad_arguments_exit_2(capsys):
    assert main(["--targets", "nope"]) == 2
    assert main(["--cases", "1"]) == 2
    assert "unknown target(s) nope" in capsys.readouterr().err
