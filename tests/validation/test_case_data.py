"""Slow validation gates of the declarative cases against measured data (issue 3), and still
water over the uneven beds.

    .venv/bin/python -m pytest -q -m slow tests/validation/test_case_data.py
"""

import math
import pathlib

import numpy as np
import pytest

import jisph
from jisph._state import Kind
from jisph._validate import compare

DATA = pathlib.Path(__file__).parent.parent / "data"


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="measured (docs/validation.md, rerun 2026-12-17 at "
                   "adf9b87): mean eq.-(22) error 28.5 %, max 232 % over 495 points at dr = "
                   "0.0038 m; the computed bore leads the data by 0.075 m at t = 0.156 s and "
                   "0.08-0.16 m after (the gate is removed instantly here; the experiment lifted "
                   "it) and runs at 1.37 against 1.21 m/s; behind the front the error is 32.0 %; "
                   "ahead of it the digitised still tailwater itself is 9.9 % off the 0.038 m at "
                   "rest (7.4 and 7.1 mm too high at the first two snapshots), so a model exact "
                   "to the true surface would score 4.8 % (the still water's error in mm carried "
                   "over each snapshot) or 6.2 % (relative): the 5 % gate is out of reach of "
                   "these data (docs/validation.md, bore section)")
def test_spheric_test5_profiles_within_5_percent():
    r = jisph.simulate("spheric_test5")
    (cmp,) = compare(r)
    assert cmp["n"] >= 400  # every measured snapshot point inside the channel
    assert cmp["mean"] <= 0.05


@pytest.mark.slow
def test_martin_moyce_front_within_5_percent_from_the_case_file():
    r = jisph.simulate("martin_moyce_1952")
    (cmp,) = compare(r)
    assert cmp["n"] >= 20
    assert cmp["mean"] <= 0.05


@pytest.mark.slow
@pytest.mark.parametrize("name", ["still_hump", "still_sill"])
def test_still_water_over_uneven_beds_for_3_s(name):
    """The default run's test for 3 s (the still tank's duration). Measured (lattice walls,
    dr = 0.01): v_max 2.1e-4 m/s over the hump, 3.4e-4 over the sill at 3 s."""
    r = jisph.simulate(jisph.load_case(DATA / f"{name}.toml", t_end=3.0))
    st = r.state
    fluid = np.asarray(st.kind) == Kind.FLUID
    speed = np.linalg.norm(np.asarray(st.velocity), axis=1)[fluid]
    level = r.case["geometry"]["fluid"][0]["level"]
    x = np.asarray(st.position)[fluid]
    assert x[:, 1].min() > -1e-9  # nothing went through the bed
    assert speed.max() < 1e-3 * math.sqrt(9.81 * level)
