"""Fuzzing the inputs the robot reads: mutations (`mutate`), and the targets with what each may raise (`targets`).

Two drivers share them: the property tests (tests/**/test_fuzz_*.py: hypothesis draws the mutation parameters,
so a failure shrinks to a small input) and `lidarpilot bench fuzz` (harness/bench/fuzz.py: plain seeded numpy
loops, 10^6 cases in minutes). benchmarks/README.md, "Fuzzing", lists the targets and their documented errors.
"""
