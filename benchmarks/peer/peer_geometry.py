"""The dam-break geometry shared by the PySPH and the jisph runs (pure Python, both venvs).

PySPH 1.0b2 `pysph/examples/dam_break_2d.py` (read from the installed package):
  container 4 x 4 m (`get_2d_tank(dx, length=4, height=4, base_center=[2, 0], num_layers=4)`:
  the innermost wall particles lie on x = 0, y = 0 and x = 4, three more layers outside);
  fluid column 1 x 2 m (`get_2d_block(dx, 1, 2, center=[0.5, 1])` then shifted by +dx in x and
  y): `int(1/dx) + 1` columns and `int(2/dx) + 1` rows of particles from x = dx, y = dx.

With the wall face taken halfway between the innermost wall row and the first fluid row
(x = dx/2, y = dx/2, and x = 4 - dx/2 on the right), as in jisph where the wall line sits dr/2
inside the solid and the first fluid row dr/2 outside, the PySPH fluid fills exactly a block
a_eff = (int(1/dx) + 1) dx wide and H_eff = (int(2/dx) + 1) dx high against the left wall, in
a tank L = 4 - dx long. jisph's `column_collapse(a=a_eff, height_ratio=H_eff/a_eff,
tank_length=L, dr=dx)` builds the same fluid lattice (same count, same positions relative to
the wall faces). Spacings dx = 1/N make the PySPH lattice spacing exactly dx.
"""

from __future__ import annotations

import math

G = 9.81
COLUMN_WIDTH = 1.0  # PySPH fluid_column_width
COLUMN_HEIGHT = 2.0  # PySPH fluid_column_height
CONTAINER_WIDTH = 4.0  # PySPH container_width
CONTAINER_HEIGHT = 4.0  # PySPH container_height (jisph's walls are 1.2 H_eff high)

# spacings of the benchmark: N = 61 -> 62 x 123 = 7626 fluid particles; N = 111 -> 112 x 223
# = 24976 (the "7.6k" and "25k")
SPACINGS = {"coarse": 1.0 / 61, "fine": 1.0 / 111}


def lattice(dx):
    """Fluid columns, rows, a_eff, H_eff and the inner tank length L for spacing dx."""
    nx = int(COLUMN_WIDTH / dx) + 1
    ny = int(COLUMN_HEIGHT / dx) + 1
    # get_2d_block places nx points over [0, 1] (linspace): its spacing is 1/(nx-1)
    sx = COLUMN_WIDTH / (nx - 1)
    sy = COLUMN_HEIGHT / (ny - 1)
    return dict(nx=nx, ny=ny, n_fluid=nx * ny, spacing_x=sx, spacing_y=sy,
                a_eff=nx * dx, H_eff=ny * dx, tank_length=CONTAINER_WIDTH - dx,
                wall_face_x=0.5 * dx)


def t_scale(a):
    """T = t sqrt(2 g / a) (Martin & Moyce, n^2 = H/a = 2), as in jisph._validate."""
    return math.sqrt(2.0 * G / a)
