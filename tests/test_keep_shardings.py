"""``sac.training.keep_shardings``: a leaf already on its sharding is returned as it is
(no copy), a leaf a program handed back elsewhere goes back, values unchanged. Two
forced CPU devices in a child process (XLA's device count is fixed when JAX starts);
the sharded run that needs it is tests/test_sweep_sharding.py."""

import json

import jax
import jax.numpy as jnp

from rlvlmf_jax.sac.training import keep_shardings, shardings

_CHILD = """
import json
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from rlvlmf_jax.sac.training import keep_shardings, shardings

mesh = Mesh(np.array(jax.devices()), ("seed",))
split, whole = NamedSharding(mesh, P("seed")), NamedSharding(mesh, P())
state = {"kept": jax.device_put(jnp.arange(8.0).reshape(2, 4), split),
         "count": jax.device_put(jnp.int32(3), whole)}
layout = shardings(state)
# a value a program makes afresh is not on the seed sharding (here: on one device)
fresh = jax.jit(lambda k: jax.random.normal(k, (2, 4)))(jax.random.PRNGKey(0))
out = keep_shardings({"kept": fresh, "count": state["count"]}, layout)
same = keep_shardings(state, layout)
print("RESULT " + json.dumps({
    "devices": jax.device_count(),
    "fresh_was_split": fresh.sharding == split,
    "moved_to_split": out["kept"].sharding == split,
    "values_kept": bool(np.array_equal(np.asarray(out["kept"]), np.asarray(fresh))),
    "untouched_is_same_object": all(same[k] is state[k] for k in state)}))
"""


def test_one_device_leaves_everything_as_it_is():
    state = {"a": jnp.ones((2, 3)), "b": (jnp.int32(1), jnp.zeros(4, bool))}
    out = keep_shardings(state, shardings(state))
    assert all(x is y for x, y in zip(jax.tree.leaves(out), jax.tree.leaves(state)))


def test_a_leaf_handed_back_replicated_goes_back_to_its_seed_sharding(tmp_path, plumbing_child):
    proc = plumbing_child(["-c", _CHILD], cwd=tmp_path,
                          xla_flags="--xla_force_host_platform_device_count=2")
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT "))
    assert json.loads(line[len("RESULT "):]) == {
        "devices": 2, "fresh_was_split": False, "moved_to_split": True, "values_kept": True,
        "untouched_is_same_object": True}
