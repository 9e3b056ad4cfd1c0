"""float32 against float64 with the default scheme on this machine's CPU: wall time and the
validation error of each case, the two dtypes alternated in one process (issue 30's
"precision by measurement").

    python -m benchmarks.investigations.float32_rows [--rounds 2] [--cases NAME ...]
        [--once NAME ...]

Each row is `benchmarks.scheme_rows.run` (the case through `jisph.simulate`, compilation
included, eq. (22) against the case's data) with `solver.dtype` float64, then float32 (whose
CG tolerance is 1e-4, `SceneConfig.cg_rtol`); `--cases` are run `--rounds` times, `--once`
cases once each (the long ones). The hump runs to 0.8 s, Ritter's window. Writes
benchmarks/results/float32_rows.json.
"""

from __future__ import annotations

import argparse
import json
import pathlib

from benchmarks._common import commit_of, cpu_model
from benchmarks.scheme_rows import run

ROOT = pathlib.Path(__file__).resolve().parents[2]
OUT = ROOT / "benchmarks" / "results" / "float32_rows.json"
OVER = {"ozmen_cagatay_2014": {"run.t_end": 0.8}}
DTYPES = ("float64", "float32")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--cases", nargs="*", default=["martin_moyce_1952", "buchner_2002",
                                                     "ozmen_cagatay_2014", "koshizuka_1995"])
    ap.add_argument("--once", nargs="*", default=["spheric_test5"])
    args = ap.parse_args(argv)
    plan = [(c, r) for r in range(args.rounds) for c in args.cases] + \
           [(c, 0) for c in args.once]
    rows = []
    for case, r in plan:
        for dtype in DTYPES:
            row = run(case, {**OVER.get(case, {}), "solver.dtype": dtype})
            row.update(round=r, dtype=dtype)
            rows.append(row)
            print(json.dumps(row), flush=True)
            OUT.write_text(json.dumps(dict(machine=cpu_model(), commit=commit_of(ROOT),
                                           rows=rows), indent=1) + "\n")
    for case in dict.fromkeys(c for c, _ in plan):
        pairs = [(a, b) for a, b in zip(rows[::2], rows[1::2]) if a["case"] == case]
        ratios = [round(b["wall"] / a["wall"], 3) for a, b in pairs]
        errs = [{k: (a[k][0], b[k][0]) for k in a if k.endswith(".csv") and k in b}
                for a, b in pairs]
        print(f"{case}: float32 / float64 wall {ratios}; errors (float64, float32) {errs}")
    print(f"wrote {OUT.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
