"""Water level from particles: a flat surface within dr/2, a sloped one, and a dry bed."""

import numpy as np

from jisph import _geometry as geo
from jisph import _scenes as S


class _State:
    def __init__(self, position, kind):
        self.position, self.kind = np.asarray(position), np.asarray(kind)
        self.active = np.ones(len(kind), bool)


def test_flat_surface(tank):
    x = np.linspace(0.05, 0.95, 19)
    lv = S.level(tank.state, x, tank.config.dr)
    assert np.all(np.abs(lv - 0.5) <= tank.config.dr / 2)


def test_sloped_surface_and_dry_bed():
    dr = 0.01
    pts = geo.lattice_block(0.0, 1.0, 0.0, 0.3, dr)
    surface = 0.1 + 0.15 * pts[:, 0]  # a free surface sloping from 0.10 to 0.25 m
    pts = pts[pts[:, 1] < surface]
    st = _State(pts, np.zeros(len(pts), int))
    x = np.linspace(0.05, 0.95, 10)
    lv = S.level(st, x, dr)
    assert np.all(np.abs(lv - (0.1 + 0.15 * x)) <= dr)  # dr/2 of the lattice + the slope over ±dr
    assert S.level(st, [1.5], dr)[0] == 0.0  # no particle within dr: dry, level = floor
