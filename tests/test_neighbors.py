"""Neighbour search against brute force, and overflow recovery that changes nothing."""

import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import jisph
from jisph import Simulation
from jisph import _neighbors as nb


def brute_pairs(x, radius, include):
    d2 = np.sum((x[:, None, :] - x[None, :, :]) ** 2, axis=-1)
    ok = (d2 < radius**2) & include[:, None] & include[None, :]
    np.fill_diagonal(ok, False)
    return {(i, j) for i, j in zip(*np.nonzero(ok))}


def table_pairs(idx):
    n = idx.shape[0]
    return {(i, int(j)) for i in range(n) for j in idx[i] if j < n}


@pytest.mark.parametrize("layout", ["random", "lattice", "scene"])
def test_pairs_equal_brute_force(layout, small_tank):
    rng = np.random.default_rng(1)
    dr = 0.02
    if layout == "random":
        x = rng.uniform(0.0, 0.5, size=(600, 2))
    elif layout == "lattice":
        g = np.arange(0, 0.5, dr) + dr / 2
        x = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2) + rng.normal(0, 0.05 * dr, (625, 2))
    else:
        x = np.asarray(small_tank.state.position)
    h = 1.2 * dr
    spec = nb.NeighborSpec(origin=tuple(x.min(0) - 0.1), box=tuple(x.max(0) - x.min(0) + 0.2),
                           r_cutoff=2 * h + 0.5 * dr, skin=0.6 * dr)
    nbrs = nb.allocate(spec, jnp.asarray(x))
    include = np.ones(len(x), bool)
    include[::7] = False  # inactive particles drop out of the pruned table
    idx, over = nb.prune(nbrs.idx, jnp.asarray(x), jnp.asarray(include), 2 * h, 64)
    assert not bool(over)
    assert table_pairs(np.asarray(idx)) == brute_pairs(x, 2 * h, include)
    # the raw jax-md list holds every pair inside its own cutoff
    raw = table_pairs(np.asarray(nbrs.idx))
    assert brute_pairs(x, spec.r_cutoff, np.ones(len(x), bool)) <= raw


def test_grown_list_keeps_the_cell_capacity_and_every_pair(small_tank):
    """Growing the slots (after a neighbour overflow) must not grow the cells: jax-md adds its
    extra_capacity to both, and each cell slot costs 9 candidates per particle in a rebuild."""
    x = jnp.asarray(small_tank.state.position)
    spec = small_tank.spec
    plain = nb.allocate(spec, x)
    grown = nb.allocate(spec, x, min_capacity=plain.idx.shape[1] + 20)
    assert grown.idx.shape[1] == plain.idx.shape[1] + 20
    assert grown.cell_list_capacity == plain.cell_list_capacity
    # a rebuild with the grown list (every particle moved past half the skin) finds every pair
    moved = x.at[:, 0].add(0.6 * spec.skin)
    rebuilt = nb.update(spec, grown, moved)
    assert not bool(nb.error_bits(rebuilt))
    xm = np.asarray(moved)
    assert brute_pairs(xm, spec.r_cutoff, np.ones(len(xm), bool)) <= table_pairs(
        np.asarray(rebuilt.idx))


def test_prune_reports_overflow():
    x = np.random.default_rng(2).uniform(0, 0.1, size=(200, 2))
    spec = nb.NeighborSpec(origin=(-0.1, -0.1), box=(0.3, 0.3), r_cutoff=0.03, skin=0.005)
    nbrs = nb.allocate(spec, jnp.asarray(x))
    _, over = nb.prune(nbrs.idx, jnp.asarray(x), jnp.ones(200, bool), 0.03, 3)
    assert bool(over)


def _collapse():
    return jisph.column_collapse(a=0.05, dr=0.005, tank_length=0.25)


def test_forced_overflow_recovers_with_same_trajectory():
    t_end = 0.03
    ample = Simulation.from_scene(_collapse(), chunk_steps=32)
    ref = ample.advance(t_end)
    assert not ample.reallocations
    # just under what the collapse needs (about 20 pair and 40 list slots): both tables
    # overflow in the first chunk and one growth (x1.5) covers them, so one recompile
    tiny = Simulation.from_scene(_collapse(), chunk_steps=32, pair_capacity=14,
                                 neighbor_capacity=30)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        got = tiny.advance(t_end)
    kinds = {r["code"] for r in tiny.reallocations}
    assert any("PAIR_OVERFLOW" in k for k in kinds)
    assert any("NEIGHBOR_OVERFLOW" in k for k in kinds)
    assert tiny.capacities[2] > 14 and tiny.capacities[0] > 30
    assert any(issubclass(x.category, jisph.CapacityWarning) for x in w)
    assert int(got.step) == int(ref.step)
    np.testing.assert_allclose(np.asarray(got.position), np.asarray(ref.position),
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(got.pressure), np.asarray(ref.pressure),
                               rtol=1e-6, atol=1e-3)


def test_rebuilds_are_recorded_where_the_skin_is_crossed():
    """`StepInfo.rebuilt` (history "rebuilt") marks exactly the steps where jax-md rebuilt its
    list: where its reference positions changed, which it does when a particle has moved more
    than half the skin since the last rebuild."""
    sim = Simulation.from_scene(_collapse(), chunk_steps=1)
    half_skin = 0.5 * sim.spec.skin
    refs, xs = [np.asarray(sim.nbrs.reference_position)], [np.asarray(sim.state.position)]

    def record(s):
        refs.append(np.asarray(s.nbrs.reference_position))
        xs.append(np.asarray(s.state.position))

    sim.advance(0.06, callback=record)
    assert not sim.reallocations
    flags = np.asarray(sim.history["rebuilt"], bool)
    assert len(flags) == len(refs) - 1 == sim.steps
    changed = np.array([np.any(a != b) for a, b in zip(refs[:-1], refs[1:])])
    np.testing.assert_array_equal(flags, changed)
    assert 3 <= flags.sum() < 0.6 * len(flags)  # the collapse moves: some rebuilds, not all
    # the rule: a step rebuilds iff its start positions are past half the skin from the last
    # reference (jax-md checks the positions it is given, the state at the step's start)
    ref = sim.spec.shifted(xs[0])
    for k, flag in enumerate(flags):
        moved = np.sqrt(np.max(np.sum((np.asarray(sim.spec.shifted(xs[k])) - ref) ** 2, 1)))
        assert flag == (moved > half_skin), (k, moved, half_skin)
        if flag:
            ref = refs[k + 1]


def test_rebuild_equals_jax_mds_own_update_slot_for_slot():
    """`nb.update` rebuilds with one pass of its own over jax-md's cell list (D18): the table,
    reference positions and error bits equal jax-md's `NeighborList.update` exactly, after a
    flow has moved the particles (a rebuild), without a move (no rebuild), and where the
    particles are squeezed together so that both the list's slots and the cells overflow."""
    import jax

    sim = Simulation.from_scene(_collapse(), chunk_steps=16)
    sim.advance(0.04)
    spec, nbrs, x = sim.spec, sim.nbrs, sim.state.position

    fns = spec.fns()  # jax-md's own functions (the list's update_fn is ours, nb.Update)
    assert isinstance(nbrs.update_fn, nb.Update)

    def jax_md(nl, p):
        with jax.numpy_dtype_promotion("standard"):
            return fns.update(spec.shifted(p), nl)

    ours, theirs = jax.jit(lambda nl, p: nb.update(spec, nl, p)), jax.jit(jax_md)
    base = theirs(nbrs, x)
    origin = jnp.asarray(spec.origin)
    squeezed = origin + 0.5 * (x - origin) + 0.01  # twice the density: 4x the neighbours
    for p, rebuilt in ((x, False), (x.at[:, 0].add(0.6 * spec.skin), True),
                       (x.at[3, 1].add(0.51 * spec.skin), True), (squeezed, True)):
        a, b = ours(base, p), theirs(base, p)
        kept = np.array_equal(np.asarray(b.reference_position),
                              np.asarray(base.reference_position))
        assert kept == (not rebuilt)
        np.testing.assert_array_equal(np.asarray(a.idx), np.asarray(b.idx))
        np.testing.assert_array_equal(np.asarray(a.reference_position),
                                      np.asarray(b.reference_position))
        assert int(a.error.code) == int(b.error.code)
    assert int(nb.error_bits(ours(base, squeezed))) == int(jisph.Code.NEIGHBOR_OVERFLOW
                                                          | jisph.Code.CELL_OVERFLOW)


def test_jax_md_loads_without_its_package_init_and_a_later_import_is_complete():
    """`_partition` loads jax-md's partition and space without the package __init__ (which
    imports every module, ~10 s per process); afterwards `import jax_md` is the full package
    with the same submodule objects. In a fresh interpreter, where jax-md is not yet loaded."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from jisph import _neighbors as nb\n"
        "partition, space = nb._partition()\n"
        "assert 'jax_md.energy' not in sys.modules and 'jax_md' not in sys.modules\n"
        "import jax_md\n"
        "assert jax_md.partition is partition and jax_md.space is space\n"
        "assert callable(jax_md.energy.soft_sphere_pair) and callable(jax_md.simulate.nve)\n"
        "print('ok')\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, check=False)
    assert run.returncode == 0 and run.stdout.strip().endswith("ok"), run.stderr[-3000:]
