"""One-off investigations: each answered a design question (its result is in docs/decisions.md or
docs/history_per_case_schemes.md); kept to be rerun, not maintained with the benchmarks."""
