"""`lidarpilot bench NAME`: each module's `main(argv) -> int` prints numbers beside a baseline from the same run."""
