"""Settings every test run needs before any test module is imported.

ORT_DISABLE_TELEMETRY: some tests import onnxruntime directly (not through `runtime`, which sets it too);
onnxruntime's telemetry must be off before it initialises, or a test run writes under ~/.cache and tries to
reach the network (docs/runtime.md "Privacy and network"). Child processes the tests start inherit it; the
privacy test removes it on purpose to check that the daemon sets it itself.

Hypothesis runs derandomized (the same examples on every run: a CI result does not depend on luck; the fuzz
benchmark, `lidarpilot bench fuzz`, is where new inputs are explored) and without its per-example deadline (a
busy machine would turn slowness into failures; no test here asserts time).
"""

import os

from hypothesis import settings

os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")

settings.register_profile("lidarpilot", derandomize=True, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "lidarpilot"))
