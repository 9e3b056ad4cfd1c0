"""The whole issue-5 benchmark in one command: run time against error, the peer comparison,
scene specialisation and the stability stress suite, each writing its JSON and plot into
benchmarks/results/.

    python -m benchmarks              # everything (several hours on 2 cores; the peer is most)
    python -m benchmarks --skip peer  # without the PySPH comparison
    python -m benchmarks --only pareto stress

The peer comparison installs PySPH 1.0b2 into its own virtual environment first
(benchmarks/peer/setup.sh, about 3 minutes, once). The parts run one after another so that
their timings do not share the machine.
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
PARTS = ("pareto", "specialisation", "stress", "peer")


def _run_part(name: str) -> None:
    if name == "pareto":
        from benchmarks import pareto
        pareto.main([])
    elif name == "specialisation":
        from benchmarks import specialisation
        specialisation.main()
    elif name == "stress":
        from benchmarks import stress
        stress.main([])
    elif name == "peer":
        subprocess.run(["bash", str(HERE / "peer" / "setup.sh")], check=True)
        from benchmarks.peer import compare
        compare.main([])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", choices=PARTS, default=None, help="run only these")
    ap.add_argument("--skip", nargs="*", choices=PARTS, default=(), help="leave these out")
    args = ap.parse_args(argv)
    if args.only is not None and not args.only:
        ap.error("--only needs at least one of: " + ", ".join(PARTS))
    parts = [p for p in (args.only or PARTS) if p not in args.skip]
    for name in parts:
        t0 = time.perf_counter()
        print(f"[benchmarks] {name} ...", flush=True)
        _run_part(name)
        print(f"[benchmarks] {name}: {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
