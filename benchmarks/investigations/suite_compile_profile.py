"""Where the test suite's time goes: XLA compile, tracing and lowering per test file (D20).

A pytest plugin and its summary:

    .venv/bin/python -m pytest -q -n 2 --dist loadfile \
        -p benchmarks.investigations.suite_compile_profile
    python -m benchmarks.investigations.suite_compile_profile      # the summary of that run

The plugin adds a `jax.monitoring` listener to every worker and records, per test, its wall
time and the seconds of each jax compile event (backend compile, jaxpr tracing, lowering to
MLIR, persistent-cache hits) into $TMPDIR/jisph-suite-profile.WORKER.jsonl. The summary
prints the events' totals and each file's share. Compiles inside CLI subprocesses are not
seen (their tests show wall time only).
"""

from __future__ import annotations

import collections
import json
import os
import pathlib
import tempfile
import time

import pytest

PREFIX = pathlib.Path(tempfile.gettempdir()) / "jisph-suite-profile"
_seconds: collections.Counter = collections.Counter()
_counts: collections.Counter = collections.Counter()
_rows: list = []


def _listener(event, duration, **_):
    _seconds[event] += duration
    _counts[event] += 1


def pytest_configure(config):
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_listener)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):  # noqa: ARG001 - the hook's signature
    before, t0 = dict(_seconds), time.perf_counter()
    yield
    _rows.append(dict(test=item.nodeid, wall=time.perf_counter() - t0,
                      events={k: v - before.get(k, 0.0) for k, v in _seconds.items()}))


def pytest_sessionfinish(session):  # noqa: ARG001
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(f"{PREFIX}.{worker}.jsonl", "w") as fh:
        for row in _rows:
            fh.write(json.dumps(row) + "\n")


def main():
    rows = [json.loads(line) for f in sorted(PREFIX.parent.glob(PREFIX.name + ".*.jsonl"))
            for line in open(f)]
    if not rows:
        raise SystemExit(f"no profile under {PREFIX}.*.jsonl: run pytest with the plugin first")
    totals, files = collections.Counter(), collections.defaultdict(collections.Counter)
    for r in rows:
        name = r["test"].split("::")[0]
        files[name]["wall"] += r["wall"]
        for k, v in r["events"].items():
            totals[k] += v
            files[name][k.rsplit("/", 1)[-1]] += v
    print(f"worker time {sum(r['wall'] for r in rows):.1f} s over {len(rows)} tests")
    for k, v in totals.most_common():
        print(f"  {v:8.1f} s  {k}")
    keys = ("backend_compile_duration", "jaxpr_trace_duration", "jaxpr_to_mlir_module_duration")
    print("   wall  compile  trace  lower  file")
    for name, c in sorted(files.items(), key=lambda kv: -kv[1]["wall"]):
        print(f"{c['wall']:7.1f} " + " ".join(f"{c[k]:7.1f}" for k in keys) + f"  {name}")


if __name__ == "__main__":
    main()
