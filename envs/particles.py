"""Position-based dynamics in JAX for the deformable tasks: cloth and fluid particles.

MJX's JAX backend has no flex, so cloth (Cloth Fold) and water (Pass Water) are
particles advanced here, one environment at a time (vmap for a batch), with the MJX
scene kept only for the rigid parts and the picture.

* Cloth: position-based dynamics (Mueller et al. 2007, "Position Based Dynamics") on a
  grid of particles joined by distance constraints -- stretch (grid neighbours), shear
  (diagonals) and bending (particles two apart) -- the spring layout of FleX's cloth,
  which SoftGym used. Constraints are solved Gauss-Seidel, one *colour* at a time: the
  edges of one colour share no particle, so each colour is one gather, one vectorised
  projection and one scatter (`edge_colors` builds the colouring once, in numpy).
  Stiffness is corrected for the iteration count, ``k' = 1 - (1 - k)^(1/iters)``
  (Mueller 2007, sec. 3.3), so a cloth behaves the same for any ``iterations``.
  Self-collision uses a spatial hash rebuilt once per substep (`hash_neighbors`);
  the table is a half-space with Coulomb-like friction.
* Fluid: position-based fluids (Macklin & Mueller 2013, "Position Based Fluids"):
  a density constraint per particle with the poly6 / spiky kernels, the relaxation
  ``eps`` of eq. 11, the artificial pressure ``s_corr`` of eq. 13 against clumping
  and XSPH viscosity. A glass of a few hundred particles is small, so neighbours are
  all pairs (an [N, N] block per environment, which a GPU eats whole); the
  container's walls are boxes handled as position projections in the glass frame.

Everything is pure ``jax.numpy`` on fixed shapes: jit, vmap and scan apply.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

GRAVITY = jnp.array([0.0, 0.0, -9.81])


# ============================================================================ cloth
class Edges(NamedTuple):
    """Distance constraints grouped by colour (no particle twice within a colour)."""

    a: tuple[np.ndarray, ...]  # per colour: [E_c] first particle
    b: tuple[np.ndarray, ...]  # per colour: [E_c] second particle
    rest: tuple[np.ndarray, ...]  # per colour: [E_c] rest length
    k: tuple[np.ndarray, ...]  # per colour: [E_c] per-iteration stiffness in (0, 1]


def grid_edges(n: int, spacing: float, stiffness: tuple[float, float, float], iterations: int) -> Edges:
    """Stretch, shear and bending constraints of an ``n x n`` grid, coloured.

    Particle ``(r, c)`` is index ``r * n + c``. ``stiffness`` is (stretch, shear, bend)
    in [0, 1] for the whole solve; it is spread over ``iterations`` here.
    """
    idx = np.arange(n * n).reshape(n, n)
    groups = [  # (offset row, offset col, rest length in spacings, stiffness)
        (0, 1, 1.0, stiffness[0]), (1, 0, 1.0, stiffness[0]),
        (1, 1, np.sqrt(2.0), stiffness[1]), (1, -1, np.sqrt(2.0), stiffness[1]),
        (0, 2, 2.0, stiffness[2]), (2, 0, 2.0, stiffness[2]),
    ]
    a, b, rest, k = [], [], [], []
    for dr, dc, length, kk in groups:
        r0, r1 = 0, n - dr
        c0, c1 = max(0, -dc), min(n, n - dc)
        ia = idx[r0:r1, c0:c1].ravel()
        ib = idx[r0 + dr : r1 + dr, c0 + dc : c1 + dc].ravel()
        a.append(ia), b.append(ib)
        rest.append(np.full(ia.shape, length * spacing))
        k.append(np.full(ia.shape, 1.0 - (1.0 - kk) ** (1.0 / iterations)))
    return edge_colors(*(np.concatenate(v) for v in (a, b, rest, k)), n_particles=n * n)


def edge_colors(a, b, rest, k, n_particles: int) -> Edges:
    """Greedy edge colouring: each edge takes the first colour neither end has yet."""
    used = [set() for _ in range(n_particles)]
    color = np.zeros(len(a), np.int64)
    for e, (i, j) in enumerate(zip(a, b)):
        c = 0
        while c in used[i] or c in used[j]:
            c += 1
        color[e] = c
        used[i].add(c), used[j].add(c)
    sel = [np.nonzero(color == c)[0] for c in range(color.max() + 1)]
    f32 = lambda v: v.astype(np.float32)  # noqa: E731
    return Edges(
        tuple(a[s].astype(np.int32) for s in sel), tuple(b[s].astype(np.int32) for s in sel),
        tuple(f32(rest[s]) for s in sel), tuple(f32(k[s]) for s in sel),
    )


def project_edges(x: jax.Array, w: jax.Array, edges: Edges) -> jax.Array:
    """One Gauss-Seidel sweep over all distance constraints (Mueller 2007, eq. 10-11).

    ``x`` [N, 3] predicted positions, ``w`` [N] inverse masses (0 = pinned).
    """
    for ia, ib, rest, k in zip(*edges):
        xa, xb = x[ia], x[ib]
        wa, wb = w[ia], w[ib]
        d = xb - xa
        length = jnp.sqrt(jnp.sum(d * d, -1) + 1e-12)
        s = k * (length - rest) / (length * jnp.maximum(wa + wb, 1e-9))
        corr = s[:, None] * d
        x = x.at[ia].add(wa[:, None] * corr).at[ib].add(-wb[:, None] * corr)
    return x


def hash_neighbors(x: jax.Array, cell: float, per_cell: int, table: int) -> jax.Array:
    """Candidate neighbours within ``cell`` of every particle: int32 [N, 27 * per_cell].

    A spatial hash (Teschner et al. 2003): particles sorted by the hash of their cell,
    then for each of the 27 cells around a particle the first ``per_cell`` particles of
    that cell are read off the sorted list (``searchsorted`` finds where a cell starts).
    Missing entries are -1. Hash collisions only add candidates, which the caller's
    distance test rejects; a cell with more than ``per_cell`` particles drops some.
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
    start = jnp.searchsorted(sk, nk.ravel()).reshape(n, 27)
    slot = jnp.minimum(start[..., None] + jnp.arange(per_cell), n - 1)  # [N, 27, K]
    ok = sk[slot] == nk[..., None]
    cand = jnp.where(ok, order[slot], -1)
    return cand.reshape(n, -1)


def self_collide(x, w, cand, exclude, dist: float) -> jax.Array:
    """Pushes apart candidate pairs closer than ``dist`` (Jacobi, gather only).

    Each particle moves by its own share ``w_i / (w_i + w_j)`` of every overlap; its
    partner does the same from its own candidate list, so no scatter is needed.
    ``exclude(i, j)`` masks pairs that are close at rest (grid neighbours).
    """
    i = jnp.arange(x.shape[0])[:, None]
    j = jnp.maximum(cand, 0)
    d = x[:, None, :] - x[j]  # [N, M, 3]
    r = jnp.sqrt(jnp.sum(d * d, -1) + 1e-12)
    valid = (cand >= 0) & (j != i) & ~exclude(i, j) & (r < dist)
    wi, wj = w[:, None], w[j]
    share = jnp.where(valid, wi / jnp.maximum(wi + wj, 1e-9) * (dist - r) / r, 0.0)
    push = jnp.sum(share[..., None] * d, 1)
    return x + push / jnp.maximum(jnp.sum(valid, 1, keepdims=True), 1)


def table_contact(x_prev, x, floor: float, friction: float):
    """Keeps particles above ``floor`` and applies friction to those touching it.

    Position-based friction (Macklin et al. 2014, sec. 6.1 simplified): a particle
    in contact loses ``friction`` of its tangential displacement this substep.
    """
    below = x[:, 2] < floor
    x = x.at[:, 2].set(jnp.maximum(x[:, 2], floor))
    touch = (x[:, 2] <= floor + 1e-5)[:, None]
    tangential = (x - x_prev) * jnp.array([1.0, 1.0, 0.0])
    x = jnp.where(touch, x - friction * tangential, x)
    del below
    return x


# ============================================================================ fluid
class FluidParams(NamedTuple):
    h: float  # kernel radius
    rest_density: float  # rho_0 (mass 1 per particle)
    eps: float  # constraint relaxation (eq. 11)
    s_corr_k: float  # artificial pressure strength (eq. 13)
    s_corr_dq: float  # as a fraction of h
    viscosity: float  # XSPH c
    iterations: int


def poly6(r2, h):
    """Poly6 kernel of squared distances (3-D)."""
    c = 315.0 / (64.0 * jnp.pi * h**9)
    return jnp.where(r2 < h * h, c * (h * h - r2) ** 3, 0.0)


def spiky_grad(d, r, h):
    """Gradient of the spiky kernel at offset ``d`` [..., 3] of length ``r`` [...]."""
    c = -45.0 / (jnp.pi * h**6)
    mag = jnp.where((r < h) & (r > 1e-9), c * (h - r) ** 2 / jnp.maximum(r, 1e-9), 0.0)
    return mag[..., None] * d


def rest_density_of_lattice(spacing: float, h: float) -> float:
    """Density (unit masses) at a particle inside a cubic lattice of ``spacing``: the
    rest density that makes a lattice at that spacing neither expand nor shrink."""
    m = int(np.ceil(h / spacing)) + 1
    g = np.arange(-m, m + 1) * spacing
    r2 = (g[:, None, None] ** 2 + g[None, :, None] ** 2 + g[None, None, :] ** 2).ravel()
    c = 315.0 / (64.0 * np.pi * h**9)
    return float(np.sum(np.where(r2 < h * h, c * (h * h - r2) ** 3, 0.0)))


def fluid_density_solve(p: jax.Array, prm: FluidParams, collide) -> jax.Array:
    """Macklin & Mueller 2013, Algorithm 1, lines 8-19: density constraint iterations
    with ``collide(p) -> p`` (the container) applied after every position update."""
    h = prm.h
    dq2 = (prm.s_corr_dq * h) ** 2
    w_dq = poly6(jnp.asarray(dq2), h)

    def body(_, p):
        d = p[:, None, :] - p[None, :, :]  # [N, N, 3]
        r2 = jnp.sum(d * d, -1)
        r = jnp.sqrt(r2 + 1e-12)
        rho = jnp.sum(poly6(r2, h), 1)
        c = rho / prm.rest_density - 1.0
        grad = spiky_grad(d, r, h) / prm.rest_density  # d W_ij / d p_i, scaled
        g_i = jnp.sum(grad, 1)
        denom = jnp.sum(g_i * g_i, -1) + jnp.sum(jnp.sum(grad * grad, -1), 1)
        lam = -c / (denom + prm.eps)
        s_corr = -prm.s_corr_k * (poly6(r2, h) / w_dq) ** 4
        coef = lam[:, None] + lam[None, :] + s_corr
        dp = jnp.sum(coef[..., None] * grad, 1)
        return collide(p + dp)

    return jax.lax.fori_loop(0, prm.iterations, body, p)


def xsph(p: jax.Array, v: jax.Array, prm: FluidParams) -> jax.Array:
    """XSPH viscosity (eq. 17): velocities blended with their neighbours'."""
    d = p[:, None, :] - p[None, :, :]
    wgt = poly6(jnp.sum(d * d, -1), prm.h)
    dv = v[None, :, :] - v[:, None, :]
    return v + prm.viscosity * jnp.sum(wgt[..., None] * dv, 1) / prm.rest_density
