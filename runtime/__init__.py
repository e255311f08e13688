"""The on-robot runtime (docs/runtime.md).

Importing this package turns onnxruntime's telemetry off before onnxruntime can be loaded: every importer
of runtime.policy (the daemon, `lidarpilot evaluate`, replay, the training stack, the tests) comes through
here first. onnxruntime 1.29 and later ship telemetry in their Linux wheels that writes a device id and an
event queue under ~/.cache/Microsoft/DeveloperTools/.onnxruntime/ at once and tries to reach Microsoft's
event collector some seconds later; ORT_DISABLE_TELEMETRY=1, set before onnxruntime initialises, turns all
of it off (docs/runtime.md "Privacy and network"). A value the user set is left as it is.
"""

import os

os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")
