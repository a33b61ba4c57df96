"""Pass Water (SoftGym's PassWater1D, as RL-VLM-F ran it) in JAX.

A glass -- a floor and four thin walls -- holds ``dims`` = 8 x 8 x 6 (384) fluid
particles and slides along x on a table; the goal is to bring it onto the red circle
at ``x = target`` without spilling. SoftGym simulated the water with FleX; here it is
position-based fluids (``envs/particles.py``, Macklin & Mueller 2013) at SoftGym's
particle spacing (fluid radius 0.03 x rest distance 0.5 = 1.5 cm).

* action: 1-D in [-1, 1], the glass velocity as a fraction of ``MAX_SPEED`` for the
  ``substeps`` substeps of one step (SoftGym: a position delta per FleX step, repeated
  8 times). Velocity jumps between steps are what slosh the water.
* observation (the authors' 7-d key-point state): glass x, inner length, inner width
  and height of the glass, water height in it, fraction of particles in and out.
* GT progress and reward (the authors' reward): ``-|x - target| - 10 * spilled``.
* success: within ``SUCCESS_DISTANCE`` of the target with at most ``SUCCESS_SPILL``
  of the particles outside the glass (stricter than the authors' ``reward > -0.36``,
  which a glass 0.3 m short of the target passed).
* randomisation: glass inner size (12.8-13.8 cm for the default block), height (the
  water's rest level plus 1.5-3.5 cm, as SoftGym's glasses: a sharp start spills),
  start x (+-5 cm).

The glass walls are position projections in the glass frame (``_collide``): water
that was inside the glass (or in the column above its opening) is kept inside its
inner box; water outside is pushed out of the walls; the table holds everything.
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

SPACING = 0.015  # particle rest distance (SoftGym: radius 0.03 x rest_dis_coef 0.5)
WALL = 0.008  # glass wall thickness
MAX_SPEED = 0.5  # m/s of glass motion at |action| = 1
X_RANGE = (-0.25, 0.9)  # the glass stays on this stretch of the table
SPILL_PENALTY = 10.0  # the authors' water_penalty_coef
RIM = (0.015, 0.035)  # m of glass above the water's rest level
MIN_DISTANCE = 0.5 * SPACING  # no two particles closer (keeps them from merging)
SUCCESS_DISTANCE = 0.05
SUCCESS_SPILL = 0.05
WATER = (0.20, 0.45, 0.95)
DROPLET = 0.6 * SPACING  # drawn radius: a little over half the spacing, so water looks whole
GLASS = (0.85, 0.92, 0.97)
GLASS_ALPHA = 0.22


def default_config() -> dict[str, Any]:
    """Constructor arguments of `PassWater` and their defaults."""
    return {"dims": (8, 8, 6), "substeps": 8, "dt": 1.0 / 120.0, "iterations": 3, "randomize": True}


@struct.dataclass
class WaterPhysics:
    x: jax.Array  # [N, 3] particle positions
    v: jax.Array  # [N, 3] particle velocities
    glass: jax.Array  # [4] floor-centre x, inner half-length, inner half-width, height
    glass_v: jax.Array  # [] glass velocity along x


@struct.dataclass
class WaterFrame:
    x: jax.Array  # [N, 3]
    glass: jax.Array  # [4]


class PassWater(ParticleTask):
    name = "pass-water"
    goal = (
        "to move the container, which holds water, to be as close to the red circle as "
        "possible without causing too many water droplets to spill"
    )
    horizon = 75  # SoftGym PassWater's episode length
    camera = "side"
    hidden_groups = ()
    image_size = 64
    vlm_image_size = 300
    success_rule = "glass within 0.05 m of the red circle with at most 5% of the water outside it"

    def __init__(self, dims=(8, 8, 6), substeps: int = 8, dt: float = 1.0 / 120.0,
                 iterations: int = 3, randomize: bool = True):
        """``dims``: particles along x, y, z of the initial block (their product is the
        particle count); ``substeps`` of ``dt`` s per step; ``iterations`` of the density
        solve per substep; ``randomize`` the glass size and start at reset."""
        _check_config(dims, substeps, dt, iterations)
        xml = resources.files("rlvlmf_jax.envs").joinpath("assets/pass_water.xml").read_text()
        super().__init__(xml, n_substeps=1)
        self.dims = tuple(int(d) for d in dims)
        self.substeps, self.sub_dt = int(substeps), float(dt)
        self.randomize = bool(randomize)
        self.n_particles = int(np.prod(self.dims))
        self.target = float(self.mj_model.geom("target").pos[0])
        h = 2.0 * SPACING  # kernel radius: about 30 neighbours inside the fluid
        # s_corr off: the density constraint is unilateral, so the tensile instability
        # (clumping under negative pressure) that Macklin's artificial pressure fights
        # does not arise
        self.fluid = pbd.FluidParams(
            h=h, rest_density=pbd.rest_density_of_lattice(SPACING, h), eps=0.0,
            s_corr_k=0.0, s_corr_dq=0.3, viscosity=0.05, iterations=int(iterations),
            min_distance=MIN_DISTANCE,
        )
        # relaxation (Macklin eq. 11) relative to the constraint gradient of the lattice
        scale = _lattice_gradient_norm(SPACING, h, self.fluid.rest_density)
        self.fluid = self.fluid._replace(eps=0.05 * scale)

    @property
    def action_size(self) -> int:
        return 1

    @property
    def dt(self) -> float:
        return self.sub_dt * self.substeps

    # ---------------------------------------------------------------- physics
    def _init_physics(self, rng: jax.Array) -> WaterPhysics:
        nx, ny, nz = self.dims
        k_size, k_h, k_x = jax.random.split(rng, 3)
        lo = np.array([nx, ny]) * SPACING / 2 + 0.004  # snug fit of the block
        if self.randomize:
            half = jnp.asarray(lo) + jax.random.uniform(k_size, (2,), minval=0.0, maxval=0.01)
            rim = jax.random.uniform(k_h, (), minval=RIM[0], maxval=RIM[1])
            x0 = jax.random.uniform(k_x, (), minval=-0.05, maxval=0.05)
        else:
            half, rim, x0 = jnp.asarray(lo) + 0.005, jnp.asarray(sum(RIM) / 2), jnp.asarray(0.0)
        # as SoftGym's glasses, only a little taller than the water they hold
        level = self.n_particles * SPACING**3 / (4 * half[0] * half[1])
        height = WALL + level + rim
        g = np.stack(np.meshgrid(*[np.arange(d) for d in self.dims], indexing="ij"), -1).reshape(-1, 3)
        block = (g - (np.array(self.dims) - 1) / 2 * np.array([1, 1, 0])) * SPACING
        x = jnp.asarray(block, jnp.float32) + jnp.stack([x0, 0.0, WALL + SPACING / 2])
        glass = jnp.stack([x0, half[0], half[1], height])
        return WaterPhysics(x=x, v=jnp.zeros_like(x), glass=glass, glass_v=jnp.zeros(()))

    def _collide(self, x_prev: jax.Array, p: jax.Array, glass: jax.Array) -> jax.Array:
        """Keeps water in the glass, out of its walls and above the table."""
        r = SPACING / 2
        gx, ax, ay, height = glass[0], glass[1], glass[2], glass[3]
        lp = x_prev - jnp.stack([gx, 0.0, 0.0])
        lx = p[:, 0] - gx
        column = (jnp.abs(lp[:, 0]) < ax) & (jnp.abs(lp[:, 1]) < ay)  # inside or above the opening
        inside = column & (p[:, 2] < height)
        cx = jnp.clip(lx, -ax + r, ax - r)
        cy = jnp.clip(p[:, 1], -ay + r, ay - r)
        cz = jnp.maximum(p[:, 2], WALL + r)
        p_in = jnp.stack([cx + gx, cy, cz], -1)
        # outside: push out of the walls' outer box through the nearest face (or over the rim)
        ox, oy = ax + WALL + r, ay + WALL + r
        hit = ~column & (jnp.abs(lx) < ox) & (jnp.abs(p[:, 1]) < oy) & (p[:, 2] < height + r)
        dx, dy, dz = ox - jnp.abs(lx), oy - jnp.abs(p[:, 1]), height + r - p[:, 2]
        best = jnp.argmin(jnp.stack([dx, dy, dz], -1), -1)
        out = p.at[:, 0].add(jnp.where(best == 0, jnp.sign(lx) * dx, 0.0))
        out = out.at[:, 1].add(jnp.where(best == 1, jnp.sign(p[:, 1]) * dy, 0.0))
        out = out.at[:, 2].add(jnp.where(best == 2, dz, 0.0))
        p = jnp.where(inside[:, None], p_in, jnp.where(hit[:, None], out, p))
        return p.at[:, 2].set(jnp.maximum(p[:, 2], r))

    def _substep(self, ph: WaterPhysics, glass: jax.Array) -> WaterPhysics:
        """One PBF substep (Macklin & Mueller 2013, Algorithm 1) against the moved glass."""
        dt = self.sub_dt
        v = ph.v + dt * pbd.GRAVITY
        p = ph.x + dt * v
        p = self._collide(ph.x, p, glass)
        p = pbd.fluid_density_solve(p, self.fluid, lambda q: self._collide(ph.x, q, glass))
        v = pbd.xsph(p, (p - ph.x) / dt, self.fluid)
        return ph.replace(x=p, v=v, glass=glass)

    def _advance(self, ph: WaterPhysics, action: jax.Array) -> WaterPhysics:
        speed = action[0] * MAX_SPEED

        def body(_, ph):
            gx = jnp.clip(ph.glass[0] + speed * self.sub_dt, *X_RANGE)
            return self._substep(ph, ph.glass.at[0].set(gx))

        x_before = ph.glass[0]
        ph = jax.lax.fori_loop(0, self.substeps, body, ph)
        return ph.replace(glass_v=(ph.glass[0] - x_before) / self.dt)

    # ---------------------------------------------------------------- ground truth
    def in_glass(self, ph: WaterPhysics) -> jax.Array:
        """[N] bool: inside the glass's outer box up to its rim (SoftGym's ``in_glass``)."""
        gx, ax, ay, height = ph.glass[0], ph.glass[1], ph.glass[2], ph.glass[3]
        x = ph.x
        return ((jnp.abs(x[:, 0] - gx) <= ax + WALL) & (jnp.abs(x[:, 1]) <= ay + WALL)
                & (x[:, 2] <= height + WALL))

    def spilled(self, ph: WaterPhysics) -> jax.Array:
        return 1.0 - jnp.mean(self.in_glass(ph).astype(jnp.float32))

    def _progress(self, ph: WaterPhysics) -> jax.Array:
        return -jnp.abs(ph.glass[0] - self.target) - SPILL_PENALTY * self.spilled(ph)

    def _success_now(self, ph: WaterPhysics) -> jax.Array:
        close = jnp.abs(ph.glass[0] - self.target) <= SUCCESS_DISTANCE
        return close & (self.spilled(ph) <= SUCCESS_SPILL)

    def _observe(self, ph: WaterPhysics) -> jax.Array:
        inside = self.in_glass(ph)
        level = jnp.max(jnp.where(inside, ph.x[:, 2], WALL)) - WALL
        frac_in = jnp.mean(inside.astype(jnp.float32))
        g = ph.glass
        return jnp.stack([g[0], 2 * g[1], 2 * g[2], g[3], level, frac_in, 1.0 - frac_in])

    # ---------------------------------------------------------------- images
    def frame_state(self, state) -> WaterFrame:
        ph = state.pipeline_state
        return WaterFrame(x=ph.x, glass=ph.glass)

    def frame_data(self, frame: WaterFrame) -> WaterPhysics:
        return WaterPhysics(x=frame.x, v=jnp.zeros_like(frame.x), glass=frame.glass,
                            glass_v=jnp.zeros(()))

    def glass_boxes(self, glass: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Centres and half-extents [5, 3] of the floor and the four walls."""
        gx, ax, ay, h = glass[0], glass[1], glass[2], glass[3]
        b = WALL
        z = jnp.zeros(())
        centers = jnp.stack([
            jnp.stack([gx, z, z + b / 2]),
            jnp.stack([gx - ax - b / 2, z, h / 2]), jnp.stack([gx + ax + b / 2, z, h / 2]),
            jnp.stack([gx, ay + b / 2, h / 2]), jnp.stack([gx, -ay - b / 2, h / 2]),
        ])
        half = jnp.stack([
            jnp.stack([ax + b, ay + b, z + b / 2]),
            jnp.stack([z + b / 2, ay + b, h / 2]), jnp.stack([z + b / 2, ay + b, h / 2]),
            jnp.stack([ax, z + b / 2, h / 2]), jnp.stack([ax, z + b / 2, h / 2]),
        ])
        return centers, half

    def _draw(self, renderer, frame: WaterFrame) -> jax.Array:
        data = self.scene_data(jnp.zeros((0, 3)))
        scene = renderer.render(data)
        fovy = float(self.mj_model.cam_fovy[renderer.camera_id])
        k = splat.footprint(renderer, fovy, DROPLET, min_distance=0.8)  # camera >= 0.9 m away
        layer = splat.splat(renderer, fovy, data, frame.x, DROPLET, WATER, k)
        rgb = splat.composite(scene.rgb, scene.depth, layer)
        depth = jnp.minimum(scene.depth, layer.depth)
        origin, dirs = renderer.rays(data)
        centers, half = self.glass_boxes(frame.glass)
        return splat.translucent_boxes(origin, dirs, centers, half, GLASS, GLASS_ALPHA, rgb, depth)


def _check_config(dims, substeps, dt, iterations) -> None:
    """Raises a one-line ValueError for constructor arguments the physics cannot use."""
    is_int = lambda v: isinstance(v, (int, np.integer)) and not isinstance(v, bool)  # noqa: E731
    ok_dims = np.ndim(dims) == 1 and len(dims) == 3 and all(is_int(d) and d >= 1 for d in dims)
    problems = [
        (not ok_dims, f"dims must be 3 positive integers (particles along x, y, z), got {dims!r}"),
        (not (is_int(substeps) and substeps >= 1),
         f"substeps must be an integer >= 1, got {substeps!r}"),
        (not dt > 0, f"dt must be > 0 s, got {dt!r}"),
        (not (is_int(iterations) and iterations >= 1),
         f"iterations must be an integer >= 1, got {iterations!r}"),
    ]
    for bad, message in problems:
        if bad:
            raise ValueError(f"pass-water: {message}")


def _lattice_gradient_norm(spacing: float, h: float, rest_density: float) -> float:
    """sum_k |grad_k C_i|^2 at a particle inside a cubic lattice: the scale of the
    denominator of Macklin's lambda (eq. 9), used to set the relaxation eps."""
    m = int(np.ceil(h / spacing)) + 1
    g = np.arange(-m, m + 1) * spacing
    d = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    r = np.linalg.norm(d, axis=-1)
    ok = (r > 1e-9) & (r < h)
    grad = (-45.0 / (np.pi * h**6) * (h - r[ok]) ** 2 / r[ok])[:, None] * d[ok] / rest_density
    return float(np.sum(grad * grad) + np.sum(np.sum(grad, 0) ** 2))


def expert_policy(task: PassWater, state, key: jax.Array | None = None) -> jax.Array:
    """Scripted expert: a gentle trapezoidal velocity profile towards the target.

    The commanded speed is the lesser of a cruise speed and ``sqrt(2 a d)`` (so it can
    stop within the remaining distance ``d`` at deceleration ``a``), and it changes by
    at most ``a * dt`` per step from the glass's current velocity: no jerks, no slosh.
    ``key`` is unused (deterministic).
    """
    del key
    accel, cruise = 0.6, 0.3  # m/s^2, m/s
    ph = state.pipeline_state
    d = task.target - ph.glass[0]
    want = jnp.sign(d) * jnp.minimum(cruise, jnp.sqrt(2 * accel * jnp.abs(d)))
    v = ph.glass_v + jnp.clip(want - ph.glass_v, -accel * task.dt, accel * task.dt)
    return jnp.clip(v / MAX_SPEED, -1.0, 1.0)[None]
