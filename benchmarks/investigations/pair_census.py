"""Pair census (issue 5, scene specialisation): which share of the 2h pair table links two
solid particles (walls and dummies, which never move), per case at its initial state.

That share bounds what the static solid pairs (`_neighbors.SolidPairs`, on by default) can
save in the stages that loop over pairs (density, pruning, PPE assembly, mat-vec). It is only
a bound: the PPE still needs the solid-solid pairs of wetted walls, folded once onto the wall
particles (a static graph of a few partners per wall particle), and the solid rows keep
per-step tables of their fluid neighbours, whose width is set by the most-exposed row of each
block (wall line, dummies). The measured saving is in `benchmarks/specialisation.py`.

    python -m benchmarks.investigations.pair_census

Writes benchmarks/results/pair_census.json.
"""

from __future__ import annotations

import json
import pathlib
import time

import numpy as np

import jisph
from jisph import _kernels as K
from jisph import _neighbors as nb

OUT = pathlib.Path(__file__).resolve().parent.parent / "results"
CASES = (("ozmen_cagatay_2014", {}), ("soares_frazao_2002", {}), ("spheric_test5", {}),
         ("koshizuka_1995", {}), ("martin_moyce_1952", {}), ("still_tank", {}))


def census(name, overrides):
    case = jisph.load_case(name, **overrides)
    scene = case.build()
    st = scene.state
    nl = nb.allocate(scene.spec, st.position)
    idx, x, kind = np.asarray(nl.idx), np.asarray(st.position), np.asarray(st.kind)
    n = len(x)
    h = float(scene.params.h_over_dr) * case.dr
    i = np.repeat(np.arange(n), idx.shape[1])
    j = idx.ravel()
    ok = j < n
    i, j = i[ok], j[ok]
    near = np.linalg.norm(x[i] - x[j], axis=1) < K.SUPPORT * h
    i, j = i[near], j[near]
    fi, fj = kind[i] == int(jisph.Kind.FLUID), kind[j] == int(jisph.Kind.FLUID)
    solid = ~fi & ~fj
    # solids with a fluid particle within 2h ("wetted" at t = 0)
    wet = np.zeros(n, bool)
    wet[i[fj & ~fi]] = True
    dry_pairs = solid & ~wet[i] & ~wet[j]
    return dict(case=name, dr=case.dr, particles=n, solid_share=float(np.mean(kind != 0)),
                pairs=int(len(i)), fluid_fluid=float(np.mean(fi & fj)),
                fluid_solid=float(np.mean(fi ^ fj)), solid_solid=float(np.mean(solid)),
                solid_solid_both_dry=float(np.mean(dry_pairs)))


def main():
    rows = []
    for name, over in CASES:
        r = census(name, over)
        print(json.dumps(r), flush=True)
        rows.append(r)
    OUT.mkdir(exist_ok=True)
    meta = dict(date=time.strftime("%Y-%m-%d %H:%M"), note="pairs within 2h at t = 0, each "
                "ordered pair counted once per row (i, j) as in the pair table")
    (OUT / "pair_census.json").write_text(json.dumps(dict(meta=meta, results=rows), indent=1))


if __name__ == "__main__":
    main()
