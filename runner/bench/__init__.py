"""`valve bench`: the performance figures of docs/performance.md (the suite, and the Net F/T benchmark)."""
