"""Shared fixtures. jisph enables float64 at import; tolerances below are per dtype."""

import math

import numpy as np
import pytest

import jisph

TOL = {"float64": 1e-10, "float32": 1e-4}


@pytest.fixture(scope="session")
def tank():
    """Still-water tank 1 m x 0.5 m at dr = 0.02 m (the acceptance configuration)."""
    return jisph.still_tank(length=1.0, depth=0.5, dr=0.02)


@pytest.fixture(scope="session")
def small_tank():
    """A small tank for operator tests (dense matrices fit)."""
    return jisph.still_tank(length=0.3, depth=0.2, dr=0.02)


def fluid_mask(state):
    return np.asarray(state.kind) == int(jisph.Kind.FLUID)


def sqrt_gh(depth):
    return math.sqrt(9.81 * depth)
