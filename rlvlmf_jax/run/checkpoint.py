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

Damage: a complete checkpoint whose files were later truncated or lost (a full disk,
a bad copy) cannot be read. :meth:`Checkpointer.restore_latest` then says so in one
line and falls back to the next older one; with none readable it raises
:class:`CheckpointError`, one line. A checkpoint of another configuration is never
skipped over like that: it is :class:`CheckpointMismatch`.
"""

from __future__ import annotations

import errno
import logging
import sys
import warnings
from pathlib import Path
from typing import Any, Iterable

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from rlvlmf_jax import multihost
from rlvlmf_jax.errors import note

ITEMS = ("state", "replay")


class CheckpointError(Exception):
    """No checkpoint of a run can be read; printed as one line."""


class CheckpointMismatch(CheckpointError, ValueError):
    """A checkpoint holds another configuration's training state."""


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
        meta = {**(meta or {}), "step": int(step), "paths": paths, "shapes": _shapes(state)}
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
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        targets = {
            name: {
                k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=device)
                for k, v in targets[name].items()
            }
            for name in items
        }
        meta = self._matching_meta(step, paths, _shapes(abstract))  # before any array
        args = {name: ocp.args.StandardRestore(targets[name]) for name in items}
        restored = self._manager.restore(int(step), args=ocp.args.Composite(**args))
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

    def _matching_meta(self, step: int, paths: list[str], shapes: list) -> dict[str, Any]:
        """The step's meta, read alone; :class:`CheckpointMismatch` if it describes
        another training state (checkpoints older than the ``shapes`` entry are
        checked by their leaf paths only)."""
        restored = self._manager.restore(
            int(step), args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        meta = dict(restored["meta"])
        if meta.get("paths") != paths or meta.get("shapes", shapes) != shapes:
            raise CheckpointMismatch(
                f"checkpoint {self.directory / str(step)} does not match this "
                "configuration's training state (different tasks, seeds or networks?)"
            )
        return meta

    def restore_latest(
        self, abstract: Any, items: Iterable[str] = ITEMS, log=None, set_aside: bool = True
    ) -> tuple[int, Any, dict[str, Any]] | None:
        """``(step, state, meta)`` of the newest checkpoint that can be read, or None
        when there is none at all. An unreadable one is reported through ``log``
        (stderr by default) and the next older one is tried. Once one is read, with
        ``set_aside`` (a run that goes on and will save those steps again) the newer
        unreadable ones are renamed ``damaged-STEP``, by process 0 alone. When none can
        be read nothing is renamed (the cause may be the machine's, not the data's),
        and an error of the machine (too many open files, no permission, no memory) is
        raised at once."""
        log = log or note
        steps = sorted(self.all_steps(), reverse=True)
        _silence_abandoned_reads()  # a failing read reports from other threads at once
        unreadable: list[tuple[int, str]] = []
        for i, step in enumerate(steps):
            try:
                state, meta = self.restore(step, abstract, items)
            except CheckpointMismatch:
                raise
            except OSError as err:
                if err.errno in _MACHINE_ERRNOS:
                    raise
                unreadable.append((step, _first_line(err)))
            except Exception as err:  # orbax/tensorstore: ValueError, ...
                unreadable.append((step, _first_line(err)))
            else:
                self._report_unreadable(unreadable, step, log, set_aside)
                return step, state, meta
            if i + 1 < len(steps):
                log(f"checkpoint {self.directory / str(step)} cannot be read "
                    f"({unreadable[-1][1]}); trying checkpoint {steps[i + 1]}")
        if unreadable:
            step, why = unreadable[0]
            raise CheckpointError(f"no checkpoint in {self.directory} can be read "
                                  f"(newest, checkpoint {step}: {why})")
        return None

    def _report_unreadable(self, unreadable: list[tuple[int, str]], restored: int, log,
                           set_aside: bool) -> None:
        """The newer steps that could not be read, set aside (by process 0, the others
        waiting) so that the resumed run can save them again."""
        if not (unreadable and set_aside):
            return
        if multihost.is_primary():
            moved = [self._set_aside(step).name for step, _ in unreadable]
            log(f"restored checkpoint {restored}; the unreadable newer ones are moved to "
                f"{', '.join(moved)}")
        multihost.barrier("rlvlmf-checkpoint-set-aside")
        self._manager.reload()

    def _set_aside(self, step: int) -> Path:
        """Renames a damaged step out of orbax's sight (kept, for a look)."""
        aside = self.directory / f"damaged-{step}"
        n = 1
        while aside.exists():
            n += 1
            aside = self.directory / f"damaged-{step}-{n}"
        (self.directory / str(step)).rename(aside)
        return aside

    def close(self) -> None:
        self._manager.close()


# errors of the machine rather than of the checkpoint's data: nothing is set aside
_MACHINE_ERRNOS = frozenset({errno.EMFILE, errno.ENFILE, errno.EACCES, errno.EPERM,
                             errno.ENOMEM, errno.ENOSPC})


def _silence_abandoned_reads() -> None:
    """After a failed orbax read, every other pending tensorstore read of that
    checkpoint fails too and reports itself -- from other threads, at garbage
    collection, long after the restore returned: thousands of lines for one damaged
    file. :meth:`Checkpointer.restore_latest` says it once instead, so those reports
    (orbax's abandoned read coroutines, their futures, and their callbacks into the
    closed event loop) are dropped in a process that restores; nothing else is."""
    global _SILENCED
    if _SILENCED:
        return
    _SILENCED = True
    previous = sys.unraisablehook

    def hook(unraisable):
        if "_read_array_index_and_device_put" in repr(unraisable.object) \
                or _is_callback_into_closed_loop(unraisable):
            return
        previous(unraisable)

    sys.unraisablehook = hook
    warnings.filterwarnings(
        "ignore", "coroutine '_read_array_index_and_device_put' was never awaited")
    logging.getLogger("asyncio").addFilter(_keep_unless_abandoned_read)


_SILENCED = False


def _keep_unless_abandoned_read(record: logging.LogRecord) -> bool:
    """asyncio's "Future exception was never retrieved" for a tensorstore read: drop."""
    text = record.getMessage() + str(record.exc_info)
    return not ("never retrieved" in text and ("OCDBT" in text or "TensorStore" in text))


def _is_callback_into_closed_loop(unraisable) -> bool:
    if str(unraisable.exc_value) != "Event loop is closed":
        return False
    tb = unraisable.exc_traceback
    while tb is not None:
        if tb.tb_frame.f_code.co_name == "call_soon_threadsafe":
            return True
        tb = tb.tb_next
    return False


def _shapes(tree: Any) -> list[list[int]]:
    return [list(np.shape(leaf)) for leaf in jax.tree.leaves(tree)]


def _first_line(err: BaseException) -> str:
    """The first line of the innermost cause (orbax wraps tensorstore's own message).
    A context the raiser suppressed (``raise ... from None``) is not a cause: json's
    decode error hides the StopIteration it was raised beside."""
    while True:
        inner = err.__cause__ or (None if err.__suppress_context__ else err.__context__)
        if inner is None:
            break
        err = inner
    text = str(err).strip().splitlines()
    return (text[0] if text else type(err).__name__)[:240]
