"""The maintained benchmarks behind one command, each writing its JSON (and plot) into
benchmarks/results/:

    python -m benchmarks                        # everything (hours on 2 cores; peer is most)
    python -m benchmarks --skip peer            # without the PySPH comparison
    python -m benchmarks --only pareto stress   # some

Parts: pareto (run time against error), specialisation (what a scene skips), stress (the
stability stress suite), step_costs and neighbour_share (where a step's time goes),
gradient_cost (a gradient against a forward run), ensemble (batched members),
validation_report (docs/validation.md), calibrate_spheric (calibration on SPHERIC Test 5),
peer (PySPH; installs PySPH 1.0b2 into its own virtual environment first,
benchmarks/peer/setup.sh, about 3 minutes, once). They run one after another so that their
timings do not share the machine. Run separately: `python -m benchmarks.scheme_rows CASE`
(one validation row per call), `benchmarks/gpu_check.py` (on a GPU machine),
`benchmarks/scaling_estimate.py`; the one-off investigations are in
`benchmarks/investigations/`.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import pathlib
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
PARTS = ("pareto", "specialisation", "stress", "step_costs", "neighbour_share", "gradient_cost",
         "ensemble", "validation_report", "calibrate_spheric", "peer")


def _run_part(name: str) -> None:
    if name == "peer":
        subprocess.run(["bash", str(HERE / "peer" / "setup.sh")], check=True)
        module = importlib.import_module("benchmarks.peer.compare")
    else:
        module = importlib.import_module(f"benchmarks.{name}")
    if inspect.signature(module.main).parameters:
        module.main([])
    else:
        module.main()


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
