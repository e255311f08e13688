"""Development only: the closed loop over emulated devices, the HIL drills, `make demo` and every benchmark.

The top of the import chain: harness may import every package; no package imports harness. Modules here
import sim and training lazily where they can, so that `make demo` needs only the `sim` extra."""
