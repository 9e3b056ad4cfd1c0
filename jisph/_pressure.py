"""Pressure Poisson equation (17)-(19): the operator, a reporting PCG, and a dense reference.

The unknowns live on fluid and wall particles. Each dummy copies the pressure of its wall
particle (P = E q, E the copy map), and the operator is reduced accordingly as A = Eᵀ L E: a wall
particle's row is its own row plus the rows of its dummies. This is the Galerkin form of "two
dummy lines mirroring the wall pressure": it keeps the kernel support of wall-adjacent fluid
complete, imposes the wall Neumann condition through the copied pressure, and is exactly
symmetric — copying the dummies inside a plain mat-vec (rows of L, columns of E) is not
(TRAPS.md), and leaving the dummies out truncates the Laplacian at the wall and about doubles
the bed pressure of a still tank.

With the Laplacian of eq. (8) written as ∇·((1/ρ)∇P)_i = −(L P)_i, L P_i = Σ_j a_ij (P_i − P_j),
a_ij = a_ji ≥ 0, and a free-surface weight s_i ∈ [0, 1] (1 inside, 0 on the free surface,
eq. 11; 0 on dummies, which are not unknowns), the system solved is

    A q = s ⊙ Eᵀ b,    A = S Eᵀ L E S + (I − S²),    P = E (s ⊙ q),    b = −(rhs of eq. 19),

which for s ∈ {0, 1} is exactly the Dirichlet problem P = 0 on the free surface, and for a smooth
s (the differentiable indicator) stays symmetric positive definite. It is SPD as long as one
particle is Dirichlet (always, with a free surface).

The solve is injected: `make_cg_solve(...)` returns ``solve(system, b, x0) -> (x, SolveInfo)``;
`dense_solve` has the same signature for tests on small systems.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

import jax
import jax.numpy as jnp
from jax import lax

from ._operators import gather

# From this many fluid rows the folded mat-vec's tables are stored slot-major (decisions.md D19):
# 1.14x faster whole steps at 14.9k fluid rows, no gain at 2-3.7k
SLOT_MAJOR_MIN_ROWS = 10_000


def row_laplacian(a, idx, y, own):
    """Σ_j a_ij (y_i − y_j) on the rows of a pair table (`own` = y_i).

    The columns are gathered from y with a zero appended, so the padding index N is an
    ordinary entry and the gather needs no bounds handling (`gather`'s fill mode): 8-12 %
    faster per CG mat-vec, measured at 4.9k particles (scratch, in alternation). Every
    index of a pair table is at most N (padding = N), as `prune` and `SolidPairs` build them.
    """
    yp = jnp.concatenate([y, jnp.zeros((1,), y.dtype)])
    return jnp.sum(a, axis=1) * own - jnp.sum(a * yp.at[idx].get(mode="promise_in_bounds"),
                                              axis=1)


@dataclasses.dataclass(frozen=True)
class PPESystem:
    """The PPE operator in matrix-free form.

    Either one pair table over all rows, or (with `SolidPairs`, the default for scenes ordered
    fluid first) in blocks of rows: the fluid rows with all their neighbours (`idx`, `a`), and
    blocks of solid rows with their fluid neighbours (`solid_idx`, `solid_a`, from the rows
    `solid_start`), the wall line's block with the static solid-solid part already folded
    onto the wall particles as extra columns. Both give the same operator.

    Attributes:
      idx: ``[N, K]`` pair table (padding = N), or that of the fluid rows with the solid parts.
      a: weights a_ij ≥ 0 on `idx` (zero on padding and inactive particles).
      s: ``[N]`` free-surface weight (0 for dummies, inactive and free-surface particles).
      mirror: ``[N]`` the copy map E: a dummy's wall particle, every other particle itself.
    """

    idx: jax.Array
    a: jax.Array
    s: jax.Array
    mirror: jax.Array
    agg: Optional[jax.Array] = None  # [N] aggregate of each particle (two-level preconditioner)
    n_agg: int = 0
    solid_idx: tuple = ()  # ([rows, Ks], ...) fluid neighbours of blocks of solid rows
    solid_a: tuple = ()
    solid_start: tuple = ()  # first row of each solid block
    ext: Optional[jax.Array] = None  # [N] exterior weight of cut supports (P = 0 outside)
    # `fold`: per-step columns and weights of each table (fluid rows first, then the solid
    # blocks) with the copy map and the surface weights in them; None: not folded
    fold_col: Optional[tuple] = None
    fold_w: Optional[tuple] = None
    fold_d: Optional[tuple] = None
    slot_major: bool = False  # the folded tables stored [K, rows] (D19)

    def expand(self, q):
        """E q: dummies take the value of their wall particle."""
        return q[self.mirror]

    def reduce(self, r):
        """Eᵀ r: each dummy's entry is added to its wall particle's (and zeroed)."""
        return jax.ops.segment_sum(r, self.mirror, num_segments=r.shape[0])

    def blocks(self):
        """``(rows, idx, a)`` of each pair table of L: `rows` (a slice) are its particles."""
        out = [(slice(0, self.idx.shape[0]), self.idx, self.a)]
        for r0, idx, a in zip(self.solid_start, self.solid_idx, self.solid_a):
            out.append((slice(r0, r0 + idx.shape[0]), idx, a))
        return out

    def fold(self, slot_major: Optional[bool] = None):
        """The same operator with the copy map, the surface weights and the exterior term
        folded into per-step weights (decisions.md D13), when the solid rows have tables of
        their own (`SolidPairs`, the fluid rows first). On a fluid row i,
        A x_i = d_i x_i − Σ_j w_ij x[c_ij] with c_ij = m(j) (a dummy's wall particle),
        w_ij = s_i a_ij s_{c_ij}, d_i = s_i² (Σ_j a_ij + ext_i) + 1 − s_i²: fluid rows receive
        no dummy's entry under Eᵀ. On a solid row r, (L E S x)_r = e_r x[m(r)] − Σ_j v_rj
        x[c_rj] with e_r = (Σ_j a_rj + ext_r) s_{m(r)} and v_rj = a_rj s_{c_rj}, then Eᵀ adds
        each dummy's row to its wall particle's (a scatter over the solid rows only). A mat-vec
        is then gathers and sums over weights built once per step, with no copy E of the
        iterate and no row sums of the weights. The tables are stored [K, rows] if
        `slot_major`, by default from `SLOT_MAJOR_MIN_ROWS` fluid rows (decisions.md D19)."""
        n, f = self.s.shape[0], self.idx.shape[0]
        starts = tuple(self.solid_start)
        if not self.solid_idx or starts[0] != f or sum(
                i.shape[0] for i in self.solid_idx) != n - f:
            return self
        mp = jnp.concatenate([self.mirror, jnp.array([n], self.mirror.dtype)])
        sp = jnp.concatenate([self.s, jnp.zeros((1,), self.s.dtype)])
        ext = self.ext if self.ext is not None else jnp.zeros_like(self.s)
        col = mp[self.idx]
        si = self.s[:f]
        w = si[:, None] * self.a * sp[col]
        d = si**2 * (jnp.sum(self.a, axis=1) + ext[:f]) + 1.0 - si**2
        cols, ws, es = [], [], []
        for r0, idx, a in zip(starts, self.solid_idx, self.solid_a):
            rows = slice(r0, r0 + idx.shape[0])
            c = mp[idx]
            cols.append(c)
            ws.append(a * sp[c])
            es.append((jnp.sum(a, axis=1) + ext[rows]) * self.s[self.mirror[rows]])
        cols, ws = (col, *cols), (w, *ws)
        if slot_major is None:
            slot_major = f >= SLOT_MAJOR_MIN_ROWS
        if slot_major:  # stored [K, rows], summed slot by slot (D19)
            cols, ws = tuple(c.T for c in cols), tuple(v.T for v in ws)
        return dataclasses.replace(self, fold_col=cols, fold_w=ws, fold_d=(d, *es),
                                   slot_major=bool(slot_major))

    def matvec(self, x):
        if self.fold_col is not None:
            return self._folded_matvec(x)
        y = self.expand(self.s * x)
        ly = jnp.concatenate([row_laplacian(a, idx, y, y[rows])
                              for rows, idx, a in self.blocks()])
        if self.ext is not None:
            ly = ly + self.ext * y
        return self.s * self.reduce(ly) + (1.0 - self.s**2) * x

    def _folded_matvec(self, x):
        f = self.idx.shape[0]
        xp = jnp.concatenate([x, jnp.zeros((1,), x.dtype)])

        def off(c, w):  # Σ_k w_ik x[c_ik] on each row i
            if not self.slot_major:  # [rows, K]: one reduction along each row
                return jnp.sum(w * xp.at[c].get(mode="promise_in_bounds"), axis=1)
            acc = w[0] * xp.at[c[0]].get(mode="promise_in_bounds")  # [K, rows]: slot by slot
            for k in range(1, c.shape[0]):
                acc = acc + w[k] * xp.at[c[k]].get(mode="promise_in_bounds")
            return acc

        top = self.fold_d[0] * x[:f] - off(self.fold_col[0], self.fold_w[0])
        low = [e * x[self.mirror[r0:r0 + e.shape[0]]] - off(c, w) for r0, c, w, e in zip(
            self.solid_start, self.fold_col[1:], self.fold_w[1:], self.fold_d[1:])]
        low = jax.ops.segment_sum(jnp.concatenate(low), self.mirror[f:] - f,
                                  num_segments=x.shape[0] - f)
        s = self.s[f:]
        return jnp.concatenate([top, s * low + (1.0 - s**2) * x[f:]])

    def diagonal(self):
        """diag(A); the pairs inside one wall-dummy group cancel in Eᵀ L E."""
        own = []
        for rows, idx, a in self.blocks():
            other = gather(self.mirror, idx) != self.mirror[rows][:, None]
            own.append(jnp.sum(jnp.where(other, a, 0.0), axis=1))
        d = jnp.concatenate(own)
        if self.ext is not None:
            d = d + self.ext
        d = self.reduce(d)
        return self.s**2 * d + (1.0 - self.s**2)

    def coarse_matrix(self):
        """Galerkin coarse operator A_c = R A Rᵀ (dense, ``[n_agg, n_agg]``) of the aggregation
        R[I, k] = s_k [agg_k = I]: with y = E(s ⊙ Rᵀ X), xᵀ A x = ½ Σ a_ij (y_i − y_j)² +
        Σ (1 − s²) x², so each pair adds a_ij v_i² to (I_i, I_i) and −a_ij v_i v_j to (I_i, I_j),
        v_i = s_{m(i)}², I_i = agg_{m(i)}. Aggregates without weight get a unit diagonal."""
        n = self.n_agg
        v = (self.s**2)[self.mirror]
        ia = self.agg[self.mirror]
        flat, vals = [], []
        for rows, idx, a in self.blocks():
            vi, ii = v[rows], ia[rows]
            vj, ja = gather(v, idx), gather(ia, idx)
            rr = jnp.broadcast_to(ii[:, None], ja.shape)
            flat += [(rr * n + rr).ravel(), (rr * n + ja).ravel()]
            vals += [(a * vi[:, None] ** 2).ravel(), (-a * vi[:, None] * vj).ravel()]
        own = (1.0 - self.s**2) * self.s**2
        flat, vals = flat + [self.agg * n + self.agg], vals + [own]
        if self.ext is not None:
            flat.append(ia * n + ia)
            vals.append(self.ext * v**2)
        flat = jnp.concatenate(flat)
        vals = jnp.concatenate(vals)
        ac = jax.ops.segment_sum(vals, flat, num_segments=n * n).reshape(n, n)
        d = jnp.diagonal(ac)
        empty = d <= 1e-12 * jnp.max(d)
        return jnp.where(empty[:, None] | empty[None, :], 0.0, ac) + jnp.diag(
            empty.astype(ac.dtype))


jax.tree_util.register_dataclass(
    PPESystem, data_fields=["idx", "a", "s", "mirror", "agg", "solid_idx", "solid_a", "ext",
                            "fold_col", "fold_w", "fold_d"],
    meta_fields=["n_agg", "solid_start", "slot_major"])


def coarse_layout(n_particles: int, coarse_size: int, dr: float) -> tuple:
    """``(side, n_agg)`` of the square aggregates: about N / (0.6 n_agg) particles each
    (unknowns are ~3/4 of N, and the cells cut by walls and the surface are partly filled), at
    least 3 dr wide; at most `coarse_size` of them, and no more than that side needs."""
    side = max(3.0, math.sqrt(n_particles / (0.6 * coarse_size)))
    n_agg = min(int(coarse_size), max(2, int(math.ceil(n_particles / (0.6 * side * side)))))
    return side * dr, n_agg


def aggregates(position, unknown, cell: float, n_max: int):
    """Aggregate number of every particle for the two-level preconditioner: the square cell of
    side `cell` it lies in, numbered in order among the cells that hold an unknown particle.
    Where more than `n_max` cells are occupied the last ones share number n_max − 1 (a coarser
    aggregate: the preconditioner weakens, the solution does not change). Returns ``(agg,
    n_used)``; particles that are not unknowns get an arbitrary valid number."""
    big = jnp.iinfo(jnp.int32).max
    lo = jnp.min(jnp.where(unknown[:, None], position, jnp.inf), axis=0)
    lo = jnp.where(jnp.isfinite(lo), lo, 0.0)
    c = jnp.clip(jnp.floor((position - lo) / cell), 0, 32767).astype(jnp.int32)
    lin = jnp.where(unknown, c[:, 0] * 32768 + c[:, 1], big)
    ids = jnp.unique(lin, size=n_max, fill_value=big)
    agg = jnp.clip(jnp.searchsorted(ids, lin), 0, n_max - 1).astype(jnp.int32)
    return agg, jnp.sum(ids < big)


@dataclasses.dataclass(frozen=True)
class ProjectionSystem:
    """Exact discrete projection: the PPE written as D(G P) with the SPH gradient G of eq. (6)
    and the difference divergence D, the pair for which D = −Gᵀ in the mass inner product.

    With π = P/ρ², (G π)_i = m Σ_j (π_i + π_j) r_ij F_ij is eq. (6) on fluid rows and
    (Gᵀ w)_k = −m Σ_j (w_j − w_k)·r_kj F_kj = −ρ_k D_k(w), so D_k(G P) = rhs_k reads
    (Gᵀ G π)_k = −ρ_k rhs_k: symmetric positive semidefinite by construction, and the corrected
    velocity u* − Δt G P satisfies the discrete continuity equation exactly on every unknown
    particle. The Brookshaw form (8) approximates D∘G only in the bulk: at a free surface or
    a wall its truncated support puts the still-water pressure gradient 1.5× off (measured),
    which keeps a still tank moving. Reduced by the dummy copy map E and the free-surface weight
    exactly as `PPESystem`; the Dirichlet rows are scaled by diag(GᵀG) for conditioning.

    Attributes:
      idx, mirror, s: as in `PPESystem`.
      g: ``[N, K, 2]`` m r_ij F_ij on the pair table.
      fluid: ``[N]`` 1.0 on active fluid rows of G (whose velocity is corrected), else 0.
    """

    idx: jax.Array
    g: jax.Array
    fluid: jax.Array
    s: jax.Array
    mirror: jax.Array
    a: Optional[jax.Array] = None  # ε ρ0³ a_ij of eq. (8): the stabilising Brookshaw part

    expand = PPESystem.expand
    reduce = PPESystem.reduce

    def gradient(self, pi):
        """(G π)_i on every row (eq. 6 with π = P/ρ²)."""
        pij = pi[:, None] + gather(pi, self.idx)
        return jnp.sum(pij[..., None] * self.g, axis=1)

    def gradient_transpose(self, w):
        w = w * self.fluid[:, None]
        dw = gather(w, self.idx) - w[:, None, :]
        return -jnp.sum(jnp.sum(dw * self.g, axis=-1), axis=1)

    def _bdiag(self):
        fj = gather(self.fluid, self.idx)
        off = jnp.sum(fj * jnp.sum(self.g * self.g, axis=-1), axis=1)
        own = self.fluid * jnp.sum(jnp.sum(self.g, axis=1) ** 2, axis=-1)
        if self.a is not None:
            other = gather(self.mirror, self.idx) != self.mirror[:, None]
            own = own + jnp.sum(jnp.where(other, self.a, 0.0), axis=1)
        return self.reduce(off + own)

    def matvec(self, x):
        y = self.expand(self.s * x)
        by = self.gradient_transpose(self.gradient(y) * self.fluid[:, None])
        if self.a is not None:
            by = by + jnp.sum(self.a, axis=1) * y - jnp.sum(self.a * gather(y, self.idx), axis=1)
        return self.s * self.reduce(by) + (1.0 - self.s**2) * lax.stop_gradient(self._dscale()) * x

    def _dscale(self):
        d = self._bdiag()
        return jnp.where(d > 0, d, 1.0)

    def diagonal(self):
        return self.s**2 * self._bdiag() + (1.0 - self.s**2) * self._dscale()


jax.tree_util.register_dataclass(
    ProjectionSystem, data_fields=["idx", "g", "fluid", "s", "mirror", "a"], meta_fields=[])


@dataclasses.dataclass(frozen=True)
class SolveInfo:
    """Diagnostics of one pressure solve: iterations, final true relative residual, converged."""

    iterations: jax.Array
    residual: jax.Array
    converged: jax.Array


jax.tree_util.register_dataclass(
    SolveInfo, data_fields=["iterations", "residual", "converged"], meta_fields=[])


def _pcg(matvec, b, x0, precond, rtol, maxiter, guard: bool = False):
    """Preconditioned CG in a while_loop; reports iterations and the true residual.

    Differs from jax.scipy.sparse.linalg.cg in that it returns the iteration count and the
    residual ||b − A x|| / ||b|| recomputed from scratch at the end (not the recursive one).
    `guard`: start from `x0` only where it beats zero (‖b − A x0‖ < ‖b‖), else from 0
    (`make_cg_solve`); costs no extra mat-vec.
    """
    dot = lambda u, v: jnp.sum(u * v)  # noqa: E731
    bnorm = jnp.sqrt(dot(b, b))
    # the recursive residual drifts from the true one by rounding; in float32 that drift is
    # about the tolerance itself (measured: true residuals 1.0002-1.25 x cg_rtol at a
    # recursive cg_rtol), so float32 iterates to half the tolerance and meets it truly
    margin = 0.5 if b.dtype == jnp.float32 else 1.0
    tol2 = (margin * rtol * bnorm) ** 2
    r0 = b - matvec(x0)
    if guard:
        better = dot(r0, r0) < dot(b, b)
        x0 = jnp.where(better, x0, jnp.zeros_like(x0))
        r0 = jnp.where(better, r0, b)
    z0 = precond(r0)
    state0 = (x0, r0, z0, dot(r0, z0), jnp.asarray(0, jnp.int32))

    def cond(st):
        _, r, _, _, k = st
        return (dot(r, r) > tol2) & (k < maxiter)

    def body(st):
        x, r, p, rz, k = st
        ap = matvec(p)
        alpha = rz / dot(p, ap)
        x = x + alpha * p
        r = r - alpha * ap
        z = precond(r)
        rz_new = dot(r, z)
        p = z + (rz_new / rz) * p
        return x, r, p, rz_new, k + 1

    x, _, _, _, k = lax.while_loop(cond, body, state0)
    res = b - matvec(x)
    safe = jnp.where(bnorm > 0, bnorm, 1.0)
    rel = jnp.where(bnorm > 0, jnp.sqrt(dot(res, res)) / safe, 0.0)
    return x, SolveInfo(k, rel, rel <= rtol * 1.0001 + 1e-30)


def preconditioner(system):
    """Jacobi, plus the additive coarse correction Rᵀ A_c⁻¹ R of `PPESystem.coarse_matrix`
    where the system carries aggregates (SceneConfig.preconditioner = "two_level"):
    M⁻¹ = D⁻¹ + Rᵀ A_c⁻¹ R, symmetric positive definite, so plain PCG applies. The coarse
    level removes the smooth error modes that Jacobi leaves to O(1/dr) iterations."""
    dinv = 1.0 / system.diagonal()
    if getattr(system, "agg", None) is None:
        return lambda r: dinv * r
    # factorised once per solve (O(n_agg³): why n_agg is capped); an explicit inverse would
    # make each iteration one mat-vec, but computing it costs ~10x the factorisation here
    chol = jax.scipy.linalg.cho_factor(system.coarse_matrix(), lower=True)
    w, agg, n = system.s, system.agg, system.n_agg

    def apply(r):
        rc = jax.ops.segment_sum(w * r, agg, num_segments=n)
        return dinv * r + w * jax.scipy.linalg.cho_solve(chol, rc)[agg]

    return apply


def make_cg_solve(rtol: float, maxiter: int):
    """Matrix-free PCG, differentiated implicitly by `lax.custom_linear_solve`: the one solve
    factory of every driver (run, ensemble, rollout). Returns ``solve(system, b, x0) -> (x,
    SolveInfo)``.

    The forward solve starts from ``x0`` (the previous pressure) where that beats zero
    (‖b − A x0‖ < ‖b‖), else from zero. `lax.custom_linear_solve` calls the forward solve also
    for the tangent systems of forward mode (`jax.jvp`, `jax.jacfwd`), whose right-hand side
    has another scale than the pressure; started from the previous pressure, a zero tangent
    right-hand side then ran CG to `maxiter` towards a zero residual and gave 0/0 = NaN
    (measured). The guard makes a zero right-hand side cost no iteration. The transposed solve
    used by reverse mode starts from zero. (With ``symmetric=True`` jax would reuse the
    warm-started forward solve for the adjoint, whose right-hand side is a tiny cotangent: the
    gradient then comes out wrong; TRAPS.md.)
    """

    def solve(system: PPESystem, b, x0):
        precond = preconditioner(lax.stop_gradient(system))

        def fwd(matvec, rhs):
            return _pcg(matvec, rhs, lax.stop_gradient(x0), precond, rtol, maxiter, guard=True)

        def adj(matvec, rhs):
            return _pcg(matvec, rhs, jnp.zeros_like(rhs), precond, rtol, maxiter)

        return lax.custom_linear_solve(system.matvec, b, fwd, adj, symmetric=False, has_aux=True)

    return solve


def dense_matrix(system: PPESystem):
    """Assemble A densely (tests and small cases only: N² memory)."""
    n = system.s.shape[0]
    eye = jnp.eye(n, dtype=system.s.dtype)
    return jax.vmap(system.matvec, in_axes=1, out_axes=1)(eye)


def dense_solve(system: PPESystem, b, x0=None):
    """Reference solve with a dense LU factorisation; same signature as the CG solve."""
    a = dense_matrix(system)
    x = jnp.linalg.solve(a, b)
    res = b - a @ x
    bn = jnp.linalg.norm(b)
    rel = jnp.where(bn > 0, jnp.linalg.norm(res) / jnp.where(bn > 0, bn, 1.0), 0.0)
    return x, SolveInfo(jnp.asarray(0, jnp.int32), rel, jnp.asarray(True))
