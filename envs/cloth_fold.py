"""Cloth Fold (diagonal), SoftGym's ClothFoldDiagonal as RL-VLM-F ran it, in JAX.

A square cloth of ``n x n`` particles (40 x 40 as SoftGym) lies flat on a table; its
top-left corner (grid index (0, 0); the camera looks from the front, so "top" is the
far edge, +y) is already held by a picker. One action is one pick-and-place, as in the
authors' env (``horizon = 1``): the 2-D action in [-1, 1] is the place location,
scaled to ``PLACE_RANGE`` metres around the table centre. The primitive lifts the
corner to ``lift`` m, carries it to the place location, lowers it, lets go and lets
the cloth settle, all inside the step (``substeps`` PBD substeps).

Cloth physics is ``envs/particles.py``: PBD stretch, shear and bending constraints,
long-range tethers to the held corner, gravity, table contact with friction and
self-collision through a spatial hash.

* observation: picker xyz + the 8 x 8 subsampled particles (rows and columns at
  ``round(linspace(0, n - 1, 8))``, so the four corners are included): 195-d.
* GT progress (the issue's definition): for every particle ``(r, c)`` of the moved
  half (``r + c < n - 1``), its horizontal distance to its mirror partner across the
  fold line, ``(n - 1 - c, n - 1 - r)``; the mean, normalised by its value for the flat
  cloth: ``progress = 1 - mean / mean_flat`` (1 = perfect fold, 0 = untouched).
* success: progress >= ``SUCCESS_PROGRESS`` = 0.9 after the step (the authors' threshold
  on their normalised performance).
* randomisation: the cloth's centre (+-3 cm) and orientation (+-15 degrees).
"""

from __future__ import annotations

from importlib import resources
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rlvlmf_jax.envs import particles as pbd
from rlvlmf_jax.envs.particle_task import ParticleTask
from rlvlmf_jax.render import particles as splat

PLACE_RANGE = 0.35  # action [-1, 1]^2 -> place xy in [-0.35, 0.35]^2 m
SUCCESS_PROGRESS = 0.9
HASH_PER_CELL = 6  # particles read per hash cell: two layers of cloth fit easily
HASH_LOAD = 8  # hash table size per particle: few collisions between cells
PARTNERS = 8  # nearest collision partners kept per particle and substep
EXPERT_INSET = 0.02  # m: the expert's place point falls short of the far corner by this
FRONT = (0.93, 0.72, 0.22)  # the cloth's top side
BACK = (0.80, 0.30, 0.22)  # its underside, seen once folded over


def default_config() -> dict[str, Any]:
    """Constructor arguments of `ClothFold` and their defaults."""
    return {
        "n": 40, "size": 0.39, "stiffness": (1.0, 0.9, 0.3), "iterations": 8,
        "friction": 0.6, "lift": 0.08, "substeps": 160, "dt": 0.01,
        "self_collision": True, "randomize": True, "partner_refresh": 1,
    }


@struct.dataclass
class ClothPhysics:
    """The simulation state; also what a frame keeps (velocities are small to store)."""

    x: jax.Array  # [N, 3] particle positions
    v: jax.Array  # [N, 3] particle velocities
    picker: jax.Array  # [3] picker position
    contact: jax.Array  # [N] int32 cloth-cloth contacts in the last substep (for friction)
    peak_speed: jax.Array  # [] fastest particle during the last action, m/s (diagnostic)
    end_speed: jax.Array  # [] fastest particle in the last substep, m/s (diagnostic: settling)


@struct.dataclass
class ClothFrame:
    x: jax.Array  # [N, 3]
    picker: jax.Array  # [3]


class ClothFold(ParticleTask):
    name = "cloth-fold"
    goal = "to fold the cloth diagonally from top left corner to bottom right corner"
    horizon = 1  # one pick-and-place, as the authors' ClothFoldDiagonal
    camera = "topdown"
    hidden_groups = (2,)  # the picker
    image_size = 64
    vlm_image_size = 300
    success_rule = (
        "1 - mean horizontal distance of the moved half's particles to their mirror "
        "partners across the diagonal / its flat-cloth value >= 0.9"
    )

    def __init__(self, n: int = 40, size: float = 0.39, stiffness=(1.0, 0.9, 0.3),
                 iterations: int = 8, friction: float = 0.6, lift: float = 0.08,
                 substeps: int = 160, dt: float = 0.01, self_collision: bool = True,
                 randomize: bool = True, partner_refresh: int = 1):
        """``n`` particles a side over ``size`` m; ``stiffness`` (stretch, shear, bend) in
        [0, 1]; ``iterations`` constraint sweeps a substep; ``friction`` with the table;
        ``lift`` m is the carrying height; ``substeps`` of ``dt`` s make one action.
        ``partner_refresh``: substeps one self-collision partner list serves (1: found
        anew every substep, as FleX does; the search is most of a step's time on a GPU,
        benchmarks/RESULTS.md)."""
        _check_config(n, size, stiffness, iterations, friction, lift, substeps, dt,
                      partner_refresh)
        xml = resources.files("rlvlmf_jax.envs").joinpath("assets/cloth_fold.xml").read_text()
        super().__init__(xml, n_substeps=1)
        self.n, self.size = int(n), float(size)
        self.spacing = self.size / (self.n - 1)
        # collision distance between layers (and twice the height above the table). A
        # particle sitting in the hole between four others is 0.71 spacing from each;
        # at 0.8 spacing the folded layer still sank through, at 1.0 it holds.
        self.thickness = 1.0 * self.spacing
        self.iterations, self.friction = int(iterations), float(friction)
        self.lift, self.substeps, self.sub_dt = float(lift), int(substeps), float(dt)
        self.self_collision, self.randomize = bool(self_collision), bool(randomize)
        self.partner_refresh = int(partner_refresh)
        self.passes = pbd.grid_passes(self.n, self.spacing, tuple(stiffness), self.iterations)
        r, c = np.divmod(np.arange(self.n * self.n), self.n)
        self._rc = np.stack([r, c], -1).astype(np.int32)
        moved = (r + c) < self.n - 1
        self._half = np.nonzero(moved)[0]
        self._mirror = ((self.n - 1 - c) * self.n + (self.n - 1 - r))[moved]
        rest = self._rest_grid()
        self._tether_rest = np.linalg.norm(rest - rest[0], axis=-1).astype(np.float32)
        flat = rest[self._half, :2] - rest[self._mirror, :2]
        self._flat_dist = float(np.mean(np.linalg.norm(flat, axis=-1)))
        sub = np.round(np.linspace(0, self.n - 1, 8)).astype(int)
        self._obs_idx = (sub[:, None] * self.n + sub[None, :]).ravel()
        self._corner = 0  # the held corner, grid (0, 0)

    @property
    def action_size(self) -> int:
        return 2

    @property
    def dt(self) -> float:
        return self.sub_dt * self.substeps

    # ---------------------------------------------------------------- physics
    def _rest_grid(self) -> np.ndarray:
        """[N, 3] the flat cloth centred at the origin; row 0 at +y (far), column 0 at -x."""
        r, c = self._rc[:, 0], self._rc[:, 1]
        half = self.size / 2
        return np.stack([c * self.spacing - half, half - r * self.spacing,
                         np.full(r.shape, self.thickness / 2)], -1).astype(np.float32)

    def _init_physics(self, rng: jax.Array) -> ClothPhysics:
        x = jnp.asarray(self._rest_grid())
        if self.randomize:
            k_rot, k_off = jax.random.split(rng)
            a = jax.random.uniform(k_rot, (), minval=-np.pi / 12, maxval=np.pi / 12)
            off = jax.random.uniform(k_off, (2,), minval=-0.03, maxval=0.03)
            rot = jnp.array([[jnp.cos(a), -jnp.sin(a)], [jnp.sin(a), jnp.cos(a)]])
            x = x.at[:, :2].set(x[:, :2] @ rot.T + off)
        return _physics(x, x[self._corner])

    def _picker_path(self, i: jax.Array, start: jax.Array, place: jax.Array):
        """Picker position and whether it still holds the corner at substep ``i``:
        lift (15% of the substeps), carry (50%), lower (10%), then release and settle."""
        t = i.astype(jnp.float32) / self.substeps
        up = start.at[2].set(self.lift)
        end = jnp.concatenate([place, jnp.array([self.thickness * 1.5])])
        over = jnp.concatenate([place, jnp.array([self.lift])])
        smooth = lambda s: s * s * (3 - 2 * s)  # noqa: E731
        seg = lambda a, b, t0, t1: a + (b - a) * smooth(jnp.clip((t - t0) / (t1 - t0), 0, 1))  # noqa: E731
        pos = jnp.where(t < 0.15, seg(start, up, 0.0, 0.15),
                        jnp.where(t < 0.65, seg(up, over, 0.15, 0.65), seg(over, end, 0.65, 0.75)))
        return pos, t < 0.75

    def _substep(self, phys: ClothPhysics, picker: jax.Array, held: jax.Array,
                 partners: jax.Array, refresh: jax.Array) -> tuple[ClothPhysics, jax.Array]:
        """One PBD substep (Mueller 2007, Algorithm 1) with the corner pinned while held.
        ``partners`` [N, PARTNERS] are the last substep's self-collision partners, found
        anew from the predicted positions where ``refresh`` (a loop-level bool, so under
        ``vmap`` this stays one branch, not both)."""
        dt = self.sub_dt
        w = jnp.ones(self.n * self.n).at[self._corner].set(jnp.where(held, 0.0, 1.0))
        floor = self.thickness / 2
        v = pbd.table_friction(phys.x, phys.v, floor, self.friction, phys.contact > 0)
        v = (v + dt * pbd.GRAVITY) * (1.0 - 0.01)  # a little air damping, so it settles
        p = phys.x + dt * v
        p = jnp.where(held, p.at[self._corner].set(picker), p)
        wg = w.reshape(self.n, self.n)
        tether_rest = jnp.asarray(self._tether_rest)

        if self.self_collision:
            partners = (self._find_partners(p) if self.partner_refresh == 1 else
                        jax.lax.cond(refresh, self._find_partners, lambda _: partners, p))

        def sweep(_, carry):
            p, _ = carry
            g = pbd.project_grid(p.reshape(self.n, self.n, 3), wg, self.passes).reshape(-1, 3)
            g = jnp.where(held, pbd.tether(g, w, picker, tether_rest), g)
            count = jnp.zeros(g.shape[0], jnp.int32)
            if self.self_collision:  # a constraint like the others (Mueller 2007, sec. 3.4)
                g, count = pbd.self_collide(g, w, partners, self.thickness)
            return g.at[:, 2].set(jnp.maximum(g[:, 2], floor)), count

        p, contact = jax.lax.fori_loop(0, self.iterations, sweep, (p, jnp.zeros(p.shape[0], jnp.int32)))
        p = jnp.where(held, p.at[self._corner].set(picker), p)
        return phys.replace(x=p, v=(p - phys.x) / dt, picker=picker, contact=contact), partners

    @property
    def reach(self) -> float:
        """How far self-collision partners are looked for: a thickness plus a substep's
        motion."""
        return 1.5 * self.thickness

    def candidates(self, p: jax.Array) -> jax.Array:
        """The spatial hash's candidate partners within ``reach``: int32 [N, 27 x 6]."""
        return pbd.hash_neighbors(p, self.reach, HASH_PER_CELL, HASH_LOAD * self.n * self.n + 1)

    def _find_partners(self, p: jax.Array) -> jax.Array:
        """The nearest ``PARTNERS`` particles within ``reach``, grid neighbours
        excepted (the constraints keep those apart): int32 [N, PARTNERS]."""
        return pbd.prune_candidates(p, self.candidates(p), self._near_in_grid, self.reach,
                                    PARTNERS)

    def _near_in_grid(self, i: jax.Array, j: jax.Array) -> jax.Array:
        (ri, ci), (rj, cj) = jnp.divmod(i, self.n), jnp.divmod(j, self.n)
        return (jnp.abs(ri - rj) <= 1) & (jnp.abs(ci - cj) <= 1)

    def _advance(self, phys: ClothPhysics, action: jax.Array) -> ClothPhysics:
        place = action * PLACE_RANGE
        start = phys.x[self._corner]

        def body(i, carry):
            ph, partners, peak = carry
            picker, held = self._picker_path(i, start, place)
            ph, partners = self._substep(ph, picker, held, partners,
                                         i % self.partner_refresh == 0)
            return ph, partners, jnp.maximum(peak, _max_speed(ph.v))

        none = jnp.full((self.n * self.n, PARTNERS), -1, jnp.int32)
        init = (phys.replace(picker=start), none, jnp.zeros(()))
        phys, _, peak = jax.lax.fori_loop(0, self.substeps, body, init)
        # the cloth is at rest between actions (its residual speed is kept as end_speed)
        return phys.replace(v=jnp.zeros_like(phys.v), peak_speed=peak,
                            end_speed=_max_speed(phys.v))

    # ---------------------------------------------------------------- ground truth
    def fold_distance(self, x: jax.Array) -> jax.Array:
        """Mean horizontal distance of the moved half's particles to their mirror
        partners (m). Horizontal, because a folded layer lies one cloth thickness above
        its partner: in 3-D a perfect fold would score ``thickness / flat`` short of 1
        and the score would depend on the particle resolution."""
        d = x[self._half, :2] - x[self._mirror, :2]
        return jnp.mean(jnp.sqrt(jnp.sum(d * d, -1) + 1e-12))

    def _progress(self, phys: ClothPhysics) -> jax.Array:
        return 1.0 - self.fold_distance(phys.x) / self._flat_dist

    def _success_now(self, phys: ClothPhysics) -> jax.Array:
        return self._progress(phys) >= SUCCESS_PROGRESS

    def _observe(self, phys: ClothPhysics) -> jax.Array:
        return jnp.concatenate([phys.picker, phys.x[self._obs_idx].reshape(-1)])

    # ---------------------------------------------------------------- images
    def frame_state(self, state) -> ClothFrame:
        ph = state.pipeline_state
        return ClothFrame(x=ph.x, picker=ph.picker)

    def frame_data(self, frame: ClothFrame) -> ClothPhysics:
        return _physics(frame.x, frame.picker)

    def _draw(self, renderer, frame: ClothFrame) -> jax.Array:
        data = self.scene_data(frame.picker[None])
        scene = renderer.render(data)
        fovy = float(self.mj_model.cam_fovy[renderer.camera_id])
        # surfels of 0.85 spacing cover the sheet up to 20% stretch (0.71 when unstretched)
        k = splat.footprint(renderer, fovy, 0.85 * self.spacing, min_distance=0.6)
        grid = frame.x.reshape(self.n, self.n, 3)
        normals = -splat.grid_normals(grid).reshape(-1, 3)  # +z for the flat cloth
        layer = splat.splat(renderer, fovy, data, frame.x, 0.85 * self.spacing, FRONT, k,
                            surface_normals=normals, back_color=BACK)
        return splat.composite(scene.rgb, scene.depth, layer)


def _physics(x: jax.Array, picker: jax.Array) -> ClothPhysics:
    """Cloth at rest at ``x`` [N, 3] with the picker at ``picker`` [3]."""
    zero = jnp.zeros(())
    return ClothPhysics(x=x, v=jnp.zeros_like(x), picker=picker,
                        contact=jnp.zeros(x.shape[0], jnp.int32), peak_speed=zero, end_speed=zero)


def _max_speed(v: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.max(jnp.sum(v * v, -1)))


def _check_config(n, size, stiffness, iterations, friction, lift, substeps, dt,
                  partner_refresh) -> None:
    """Raises a one-line ValueError for constructor arguments the physics cannot use."""
    ks = [float(k) for k in np.ravel(stiffness)]
    problems = [
        (not (isinstance(n, (int, np.integer)) and n >= 8),
         f"n must be an integer >= 8 (particles a side; the state subsamples 8 x 8), got {n!r}"),
        (not size > 0, f"size must be > 0 m, got {size!r}"),
        (len(ks) != 3 or not all(0.0 <= k <= 1.0 for k in ks),
         f"stiffness must be 3 values (stretch, shear, bend) in [0, 1], got {stiffness!r}"),
        (not (isinstance(iterations, (int, np.integer)) and iterations >= 1),
         f"iterations must be an integer >= 1, got {iterations!r}"),
        (not 0.0 <= friction <= 1.0, f"friction must be in [0, 1], got {friction!r}"),
        (not lift > 0, f"lift must be > 0 m, got {lift!r}"),
        (not (isinstance(substeps, (int, np.integer)) and substeps >= 1),
         f"substeps must be an integer >= 1, got {substeps!r}"),
        (not dt > 0, f"dt must be > 0 s, got {dt!r}"),
        (not (isinstance(partner_refresh, (int, np.integer)) and partner_refresh >= 1),
         f"partner_refresh must be an integer >= 1 (substeps), got {partner_refresh!r}"),
    ]
    for bad, message in problems:
        if bad:
            raise ValueError(f"cloth-fold: {message}")


def expert_policy(task: ClothFold, state, key: jax.Array | None = None) -> jax.Array:
    """Scripted expert: place the held corner on the opposite (bottom-right) corner.

    The observation's first and last subsampled particles are grid (0, 0) and
    (n-1, n-1). The place point is the far corner pulled ``EXPERT_INSET`` m back
    along the diagonal: once released, the folded layer slides outwards by about that
    much as the crease relaxes. ``key`` is unused (deterministic)."""
    del key
    near, far = state.obs[3:5], state.obs[-3:-1]
    diag = (near - far) / jnp.maximum(jnp.linalg.norm(near - far), 1e-6)
    return jnp.clip((far + EXPERT_INSET * diag) / PLACE_RANGE, -1.0, 1.0)
