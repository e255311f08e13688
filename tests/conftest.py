"""Settings every test run needs before any test module is imported.

ORT_DISABLE_TELEMETRY: some tests import onnxruntime directly (not through `runtime`, which sets it too);
onnxruntime's telemetry must be off before it initialises, or a test run writes under ~/.cache and tries to
reach the network (docs/runtime.md "Privacy and network"). Child processes the tests start inherit it; the
privacy test removes it on purpose to check that the daemon sets it itself.
"""

import os

os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")
