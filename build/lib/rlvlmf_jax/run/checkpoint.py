"""Orbax checkpoints of the whole training state.

A checkpoint is one orbax step directory ``RUN_DIR/checkpoints/<env_steps>/`` with
three items:

* ``state``  -- every leaf of the ``TrainState`` except the replay buffers' data:
  parameters, optimiser states, temperature, environment states, RNG keys, counters;
* ``replay`` -- the replay buffers (the bulk; skipped when only the policy is needed);
* ``meta``   -- JSON: env steps, chunks, the leaf paths (checked on restore).

The pytree is stored as a flat ``{leaf index: array}`` dict, leaving out zero-size
leaves (orbax refuses them; e.g. ``mocap_pos [0, 3]`` of a task without mocap bodies),
which are rebuilt as zeros from the abstract state on restore.

Atomicity: orbax writes a step into a temporary directory and renames it when
complete, and lists only completed steps, so a run killed mid-save leaves at most a
``*.orbax-checkpoint-tmp*`` directory that :meth:`Checkpointer.latest_step` never
returns. Saves are synchronous: the next chunk donates the state's buffers, so a save
must be done reading them before training continues.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

ITEMS = ("state", "replay")


def _is_replay(path: tuple) -> bool:
    return jax.tree_util.keystr(path).startswith(".seeds.replay")


def _split(tree: Any) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """``{item: {index: leaf}}`` of the non-empty leaves, and every leaf's path."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    items: dict[str, dict[str, Any]] = {name: {} for name in ITEMS}
    paths = []
    for i, (path, leaf) in enumerate(leaves):
        paths.append(jax.tree_util.keystr(path))
        if int(np.prod(leaf.shape)) == 0:
            continue
        items["replay" if _is_replay(path) else "state"][f"{i:05d}"] = leaf
    return items, paths


class Checkpointer:
    """Saves and restores ``TrainState``s under ``directory`` (one per env step)."""

    def __init__(self, directory: Path | str, keep: int = 2):
        self.directory = Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, enable_async_checkpointing=False, create=True
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def latest_step(self) -> int | None:
        """The newest *complete* checkpoint's step, or None."""
        self._manager.reload()
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        self._manager.reload()
        return list(self._manager.all_steps())

    def save(self, step: int, state: Any, meta: dict[str, Any] | None = None) -> None:
        items, paths = _split(state)
        meta = {**(meta or {}), "step": int(step), "paths": paths}
        args = {name: ocp.args.StandardSave(items[name]) for name in ITEMS}
        self._manager.save(
            int(step), args=ocp.args.Composite(meta=ocp.args.JsonSave(meta), **args)
        )
        self._manager.wait_until_finished()

    def restore(
        self, step: int, abstract: Any, items: Iterable[str] = ITEMS
    ) -> tuple[Any, dict[str, Any]]:
        """State shaped like ``abstract`` (e.g. ``jax.eval_shape`` of the init) and the
        meta dict. Leaves of items not asked for stay abstract (ShapeDtypeStructs)."""
        items = tuple(items)
        flat, treedef = jax.tree_util.tree_flatten_with_path(abstract)
        targets, paths = _split(abstract)
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        targets = {
            name: {
                k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=device)
                for k, v in targets[name].items()
            }
            for name in items
        }
        args = {name: ocp.args.StandardRestore(targets[name]) for name in items}
        restored = self._manager.restore(
            int(step), args=ocp.args.Composite(meta=ocp.args.JsonRestore(), **args)
        )
        meta = dict(restored["meta"])
        if meta.get("paths") != paths:
            raise ValueError(
                f"checkpoint {self.directory / str(step)} does not match this "
                "configuration's training state (different tasks, seeds or networks?)"
            )
        values = {}
        for name in items:
            values.update(restored[name])
        leaves = []
        for i, (_, leaf) in enumerate(flat):
            if int(np.prod(leaf.shape)) == 0:
                leaves.append(jnp.zeros(leaf.shape, leaf.dtype))
            else:
                leaves.append(values.get(f"{i:05d}", leaf))
        return jax.tree_util.tree_unflatten(treedef, leaves), meta

    def close(self) -> None:
        self._manager.close()
