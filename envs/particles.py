"""Position-based dynamics in JAX for the deformable tasks: cloth and fluid particles.

MJX's JAX backend has no flex, so cloth (Cloth Fold) and water (Pass Water) are
particles advanced here, one environment at a time (vmap for a batch), with the MJX
scene kept only for the rigid parts and the picture.

* Cloth: position-based dynamics (Mueller et al. 2007, "Position Based Dynamics") on a
  grid of particles joined by distance constraints -- stretch (grid neighbours), shear
  (diagonals) and bending (particles two apart) -- the spring layout of FleX's cloth,
  which SoftGym used. Constraints are solved Gauss-Seidel one *colour* at a time: the
  edges of one colour share no particle, and on a grid a colour is a pair of strided
  slices, so a pass is dense elementwise work (no gather, no scatter; `grid_passes`).
  Stiffness is corrected for the iteration count, ``k' = 1 - (1 - k)^(1/iters)``
  (Mueller 2007, sec. 3.3). Long-range tethers to a pinned particle (Kim et al. 2012)
  keep a large cloth from stretching while it hangs from one point. Self-collision:
  a spatial hash once per substep (`hash_neighbors`), pruned to the few nearest
  partners (`prune_candidates`), projected in every solver iteration (`self_collide`).
  The table is a half-space; friction damps resting particles' velocity.
* Fluid: position-based fluids (Macklin & Mueller 2013, "Position Based Fluids"):
  a density constraint per particle with the poly6 / spiky kernels (unilateral: only
  compression is corrected), the relaxation ``eps`` of eq. 11, the artificial
  pressure ``s_corr`` of eq. 13 (off by default) and XSPH viscosity. A glass of a few
  hundred particles is small, so neighbours are all pairs (an [N, N] block per
  environment, which a GPU takes whole); the container's walls are position
  projections written by the task.

Everything is pure ``jax.numpy`` on fixed shapes: jit, vmap and scan apply.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rlvlmf_jax._topk import top_k

GRAVITY = jnp.array([0.0, 0.0, -9.81])


# ============================================================================ cloth
class GridPass(NamedTuple):
    """One colour of one constraint family of a particle grid: the edges from ``(r, c)``
    to ``(r + dr, c + dc)`` whose ``mask`` is set (no particle appears twice)."""

    dr: int
    dc: int
    rest: float  # rest length
    k: float  # per-iteration stiffness in (0, 1]
    mask: np.ndarray  # [n - dr, n - |dc|] bool: this colour's edges


def grid_passes(n: int, spacing: float, stiffness: tuple[float, float, float], iterations: int):
    """Stretch, shear and bending constraints of an ``n x n`` grid as 12 coloured passes.

    Families (FleX's spring grid): stretch (0, 1), (1, 0); shear (1, 1), (1, -1);
    bending (0, 2), (2, 0). Each is split in two colours along its offset (edges
    starting at an even / odd step), so a pass moves every particle at most once and
    the sweep is Gauss-Seidel between passes. ``stiffness`` = (stretch, shear, bend)
    for the whole solve; it is spread over ``iterations`` (Mueller 2007, sec. 3.3).
    """
    fams = [(0, 1, 1.0, stiffness[0]), (1, 0, 1.0, stiffness[0]),
            (1, 1, np.sqrt(2.0), stiffness[1]), (1, -1, np.sqrt(2.0), stiffness[1]),
            (0, 2, 2.0, stiffness[2]), (2, 0, 2.0, stiffness[2])]
    out = []
    for dr, dc, length, kk in fams:
        r, c = np.meshgrid(np.arange(n - dr), np.arange(n - abs(dc)), indexing="ij")
        step = (r // dr) if dr else (c // abs(dc))
        k_it = 1.0 - (1.0 - kk) ** (1.0 / iterations)
        for colour in (0, 1):
            out.append(GridPass(dr, dc, float(length * spacing), float(k_it), step % 2 == colour))
    return tuple(out)


def _slices(n: int, dr: int, dc: int):
    """Row/column slices of the edges' first and second particles, and their pads."""
    ca = slice(max(0, -dc), n - max(0, dc))
    cb = slice(max(0, dc), n + min(0, dc))
    pad_a = ((0, dr), (ca.start, n - ca.stop), (0, 0))
    pad_b = ((dr, 0), (cb.start, n - cb.stop), (0, 0))
    return (slice(0, n - dr), ca), (slice(dr, n), cb), pad_a, pad_b


def project_grid(x: jax.Array, w: jax.Array, passes) -> jax.Array:
    """One Gauss-Seidel sweep over a grid's distance constraints (Mueller 2007, eq. 10-11).

    ``x`` [n, n, 3] predicted positions, ``w`` [n, n] inverse masses (0 = pinned).
    Every pass is dense slices and pads of the grid (no gather, no scatter), so it
    fuses into a few elementwise kernels on any backend.
    """
    n = x.shape[0]
    for ps in passes:
        sa, sb, pad_a, pad_b = _slices(n, ps.dr, ps.dc)
        xa, xb, wa, wb = x[sa], x[sb], w[sa][..., None], w[sb][..., None]
        d = xb - xa
        length = jnp.sqrt(jnp.sum(d * d, -1, keepdims=True) + 1e-12)
        s = ps.k * (length - ps.rest) / (length * jnp.maximum(wa + wb, 1e-9))
        corr = jnp.where(jnp.asarray(ps.mask)[..., None], s * d, 0.0)
        x = x + jnp.pad(wa * corr, pad_a) + jnp.pad(-wb * corr, pad_b)
    return x


def grid_strain(x: jax.Array, passes) -> jax.Array:
    """Largest relative stretch |l / rest - 1| over the stretch constraints (diagnostic)."""
    n = x.shape[0]
    worst = jnp.zeros(())
    for ps in passes[:4]:  # the two stretch families, both colours
        sa, sb, _, _ = _slices(n, ps.dr, ps.dc)
        length = jnp.linalg.norm(x[sb] - x[sa], axis=-1)
        worst = jnp.maximum(worst, jnp.max(jnp.abs(length / ps.rest - 1.0)))
    return worst


def tether(x: jax.Array, w: jax.Array, anchor: jax.Array, rest: jax.Array) -> jax.Array:
    """Long-range attachments (Kim, Chentanez & Mueller 2012): no particle may be farther
    from the pinned ``anchor`` [3] than its rest distance ``rest`` [N] to it.

    Unilateral and one projection per particle, so it costs O(N) and removes the
    stretch a few Gauss-Seidel sweeps leave in a large cloth hanging from one point.
    """
    d = x - anchor
    r = jnp.sqrt(jnp.sum(d * d, -1) + 1e-12)
    over = jnp.maximum(r - rest, 0.0) * (w > 0)
    return x - (over / r)[:, None] * d


def hash_neighbors(x: jax.Array, cell: float, per_cell: int, table: int) -> jax.Array:
    """Candidate neighbours within ``cell`` of every particle: int32 [N, 27 * per_cell].

    A spatial hash (Teschner et al. 2003): particles sorted by the hash of their cell,
    then for each of the 27 cells around a particle the first ``per_cell`` particles of
    that cell are read off the sorted list. Where each hash value starts in the sorted
    list is one ``scatter-min`` into a ``table``-sized array, so a lookup is one gather
    (a binary search per lookup cost twice as much on a CPU). Missing entries are -1.
    Hash collisions only add candidates, which the caller's distance test rejects; a
    cell with more than ``per_cell`` particles drops some.
    """
    n = x.shape[0]
    c = jnp.floor(x / cell).astype(jnp.int32)  # [N, 3]

    def key(ci):
        h = (ci[..., 0] * 73856093) ^ (ci[..., 1] * 19349663) ^ (ci[..., 2] * 83492791)
        return jnp.mod(h, table)

    k = key(c)
    order = jnp.argsort(k)
    sk = k[order]
    off = jnp.asarray(np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3))
    nk = key(c[:, None, :] + off[None])  # [N, 27]
    first = jnp.full((table,), n, jnp.int32).at[sk].min(jnp.arange(n, dtype=jnp.int32))
    slot = first[nk][..., None] + jnp.arange(per_cell, dtype=jnp.int32)  # [N, 27, K]
    safe = jnp.minimum(slot, n - 1)
    ok = (slot < n) & (sk[safe] == nk[..., None])
    cand = jnp.where(ok, order[safe], -1)
    return cand.reshape(n, -1)


def prune_candidates(x, cand, exclude, radius: float, keep: int) -> jax.Array:
    """The ``keep`` nearest candidates closer than ``radius`` that ``exclude`` allows:
    int32 [N, keep] (-1 for none). Run once per substep, so the collision projection
    inside every solver iteration reads ``keep`` partners instead of ``27 * per_cell``."""
    i = jnp.arange(x.shape[0])[:, None]
    j = jnp.maximum(cand, 0)
    d = x[:, None, :] - x[j]
    r2 = jnp.sum(d * d, -1)
    ok = (cand >= 0) & (j != i) & ~exclude(i, j) & (r2 < radius * radius)
    score, idx = top_k(jnp.where(ok, -r2, -jnp.inf), keep)  # partitions over seeds
    return jnp.where(jnp.isfinite(score), jnp.take_along_axis(cand, idx, 1), -1)


def self_collide(x, w, partners, dist: float) -> tuple[jax.Array, jax.Array]:
    """Pushes apart partner pairs closer than ``dist`` (Jacobi, gather only).

    Each particle moves by its own share ``w_i / (w_i + w_j)`` of every overlap; its
    partner does the same from its own list, so no scatter is needed. Returns the new
    positions and the number of touching partners per particle (for friction).
    """
    j = jnp.maximum(partners, 0)
    d = x[:, None, :] - x[j]  # [N, M, 3]
    r = jnp.sqrt(jnp.sum(d * d, -1) + 1e-12)
    valid = (partners >= 0) & (r < dist)
    wi, wj = w[:, None], w[j]
    share = jnp.where(valid, wi / jnp.maximum(wi + wj, 1e-9) * (dist - r) / r, 0.0)
    count = jnp.sum(valid, 1)
    push = jnp.sum(share[..., None] * d, 1) / jnp.maximum(count, 1)[:, None]
    return x + push, count


def table_friction(x: jax.Array, v: jax.Array, floor: float, friction: float,
                   resting: jax.Array | None = None) -> jax.Array:
    """Velocities with friction applied to particles resting on the table (or on
    other cloth: ``resting`` [N] bool, e.g. those that touched a partner last substep).

    A resting particle keeps ``1 - friction`` of its horizontal velocity. It acts on the
    velocity *before* prediction (Mueller 2007, sec. 3.5: damping in the velocity
    update), so it slows inertial sliding but never undoes the constraint projections
    of the same substep -- which friction on the projected positions would, freezing
    stretch into a cloth lying on a table.
    """
    touch = x[:, 2] <= floor + 1e-4
    if resting is not None:
        touch = touch | resting
    touch = touch[:, None]
    keep = jnp.array([1.0 - friction, 1.0 - friction, 1.0])
    return jnp.where(touch, v * keep, v)


# ============================================================================ fluid
class FluidParams(NamedTuple):
    h: float  # kernel radius
    rest_density: float  # rho_0 (mass 1 per particle)
    eps: float  # constraint relaxation (eq. 11)
    s_corr_k: float  # artificial pressure strength (eq. 13)
    s_corr_dq: float  # as a fraction of h
    viscosity: float  # XSPH c
    iterations: int
    min_distance: float = 0.0  # particles closer than this are pushed apart (0: off)


def poly6(r2, h):
    """Poly6 kernel of squared distances (3-D)."""
    c = 315.0 / (64.0 * jnp.pi * h**9)
    return jnp.where(r2 < h * h, c * (h * h - r2) ** 3, 0.0)


def spiky_grad_scale(r, h):
    """The spiky kernel's gradient as a multiple of the offset: ``grad W = s(r) d``."""
    c = -45.0 / (jnp.pi * h**6)
    return jnp.where((r < h) & (r > 1e-9), c * (h - r) ** 2 / jnp.maximum(r, 1e-9), 0.0)


def rest_density_of_lattice(spacing: float, h: float) -> float:
    """Density (unit masses) at a particle inside a cubic lattice of ``spacing``: the
    rest density that makes a lattice at that spacing neither expand nor shrink."""
    m = int(np.ceil(h / spacing)) + 1
    g = np.arange(-m, m + 1) * spacing
    r2 = (g[:, None, None] ** 2 + g[None, :, None] ** 2 + g[None, None, :] ** 2).ravel()
    c = 315.0 / (64.0 * np.pi * h**9)
    return float(np.sum(np.where(r2 < h * h, c * (h * h - r2) ** 3, 0.0)))


_TIE_DIRECTION = np.array([1.0, 0.618, 0.382]) / np.linalg.norm([1.0, 0.618, 0.382])


def fluid_density_solve(p: jax.Array, prm: FluidParams, collide) -> jax.Array:
    """Macklin & Mueller 2013, Algorithm 1, lines 8-19: density constraint iterations
    with ``collide(p) -> p`` (the container) applied after every position update.

    Every pair term is a scalar times the offset ``d_ij`` (the spiky gradient is
    ``s(r) d``), so the sums are taken over scalars and only two [N, N, 3] products
    remain per iteration (the gradient sum and the position correction).
    """
    h = prm.h
    w_dq = poly6(jnp.asarray((prm.s_corr_dq * h) ** 2), h)
    # Particles closer than ``min_distance`` are pushed apart (FleX's particle collision
    # distance): the unilateral density constraint does nothing where the neighbourhood
    # is thin, and the container's projection clamps particles into its corners, so two
    # clamped into the same corner stayed merged for good (a 64-particle glass ended
    # with a third of its particles in coincident pairs). A coincident pair has no
    # direction of its own; it gets a fixed antisymmetric one, sign(i - j) u.
    n = p.shape[0]
    order = jnp.sign(jnp.arange(n)[:, None] - jnp.arange(n)[None, :]).astype(p.dtype)
    r_min = 1e-3 * h
    tie = order[..., None] * jnp.asarray(_TIE_DIRECTION, p.dtype) * r_min  # [N, N, 3]
    tie_r2 = jnp.abs(order) * r_min * r_min  # 0 on the diagonal
    inv_rho0 = 1.0 / prm.rest_density

    def body(_, p):
        d = p[:, None, :] - p[None, :, :]  # [N, N, 3]
        r2 = jnp.sum(d * d, -1)
        merged = r2 < r_min * r_min
        d = jnp.where(merged[..., None], tie, d)  # i == j stays 0: tie's diagonal is 0
        r2 = jnp.where(merged, tie_r2, r2)
        r = jnp.sqrt(r2 + 1e-12)
        w = poly6(r2, h)
        # unilateral (C >= 0): only compression is corrected. Free-surface particles have
        # too few neighbours, and pulling them in (C < 0) makes small bodies of fluid
        # clump and blow up; cohesion is left to the artificial pressure term.
        c = jnp.maximum(jnp.sum(w, 1) * inv_rho0 - 1.0, 0.0)
        g = spiky_grad_scale(r, h) * inv_rho0  # d W_ij / d p_i = g_ij d_ij, scaled
        g_i = jnp.sum(g[..., None] * d, 1)
        denom = jnp.sum(g_i * g_i, -1) + jnp.sum(g * g * r2, 1)
        lam = -c / (denom + prm.eps)
        coef = (lam[:, None] + lam[None, :]) * g
        if prm.s_corr_k:
            coef = coef - prm.s_corr_k * (w / w_dq) ** 4 * g
        if prm.min_distance > 0:
            coef = coef + separation_scale(r2, r, prm.min_distance)
        return collide(p + jnp.sum(coef[..., None] * d, 1))

    return jax.lax.fori_loop(0, prm.iterations, body, p)


def separation_scale(r2: jax.Array, r: jax.Array, dist: float) -> jax.Array:
    """[N, N] Jacobi correction, as a multiple of the offsets p_i - p_j, that moves pairs
    closer than ``dist`` apart: each particle half of every overlap, averaged over its
    overlaps. ``r2``, ``r`` [N, N] squared and plain pair distances (diagonal 0)."""
    hit = (r < dist) & (r2 > 0)
    share = jnp.where(hit, 0.5 * (dist - r) / r, 0.0)
    return share / jnp.maximum(jnp.sum(hit, 1), 1)[:, None]


def xsph(p: jax.Array, v: jax.Array, prm: FluidParams) -> jax.Array:
    """XSPH viscosity (eq. 17): velocities blended with their neighbours'."""
    d = p[:, None, :] - p[None, :, :]
    wgt = poly6(jnp.sum(d * d, -1), prm.h)
    dv = v[None, :, :] - v[:, None, :]
    return v + prm.viscosity * jnp.sum(wgt[..., None] * dv, 1) / prm.rest_density
