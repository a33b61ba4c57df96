"""Reading a trained ensemble: rewards, their spread, and preference statistics.

All functions are jitted, work under an outer jit or vmap, and take images with any
leading shape: ``frames [..., h, w, 3] -> [M, ...]`` (per member) or ``[...]``.
``chunk_size`` (static) scores the flattened frames that many at a time
(``lax.map``), bounding memory when relabelling a large replay buffer.

Preference helpers take a pair of single images (``H_seg = 1``, the paper's setting) or,
with ``segment=True``, segments whose last non-image axis is time
(``[..., H_seg, h, w, 3]``). They give what PEBBLE's query selection ranks by:
``preference_disagreement`` = std over members of ``P[sigma^1 > sigma^0]``, and
``preference_entropy`` = the members' mean Bernoulli entropy of that probability.
"""

from __future__ import annotations

import functools

import jax

from rlvlmf_jax.reward.networks import apply_ensemble
from rlvlmf_jax.reward.trainer import RewardState


@functools.partial(jax.jit, static_argnames=("chunk_size",))
def predict(state: RewardState, frames: jax.Array, chunk_size: int | None = None) -> jax.Array:
    """Every member's reward: ``[..., h, w, 3] -> [M, ...]`` (tanh range ``[-1, 1]``)."""
    if chunk_size is None:
        return apply_ensemble(state.net, state.params, frames, mode=state.member_mode)
    lead = frames.shape[:-3]
    flat = frames.reshape((-1,) + frames.shape[-3:])

    def score(x):  # one frame [h, w, 3] -> [M]; lax.map vmaps it over each chunk
        return apply_ensemble(state.net, state.params, x, mode=state.member_mode)

    per_frame = jax.lax.map(score, flat, batch_size=chunk_size)  # [N, M]
    return per_frame.T.reshape((state.n_members,) + lead)


@functools.partial(jax.jit, static_argnames=("chunk_size",))
def reward(state: RewardState, frames: jax.Array, chunk_size: int | None = None) -> jax.Array:
    """Ensemble-mean reward ``[..., h, w, 3] -> [...]`` (the reward RL trains on)."""
    return predict(state, frames, chunk_size).mean(axis=0)


@functools.partial(jax.jit, static_argnames=("chunk_size",))
def disagreement(state: RewardState, frames: jax.Array,
                 chunk_size: int | None = None) -> jax.Array:
    """Std over members of the reward: ``[..., h, w, 3] -> [...]``."""
    return predict(state, frames, chunk_size).std(axis=0)


@functools.partial(jax.jit, static_argnames=("segment",))
def preference_probs(state: RewardState, frames_0: jax.Array, frames_1: jax.Array,
                     segment: bool = False) -> jax.Array:
    """Each member's ``P[sigma^1 > sigma^0]`` (Eq. 1): ``[M, ...]``."""
    r0, r1 = predict(state, frames_0), predict(state, frames_1)
    if segment:
        r0, r1 = r0.sum(axis=-1), r1.sum(axis=-1)
    return jax.nn.sigmoid(r1 - r0)


@functools.partial(jax.jit, static_argnames=("segment",))
def preference_disagreement(state: RewardState, frames_0: jax.Array, frames_1: jax.Array,
                            segment: bool = False) -> jax.Array:
    """PEBBLE's disagreement: std over members of ``P[sigma^1 > sigma^0]``, ``[...]``."""
    return preference_probs(state, frames_0, frames_1, segment).std(axis=0)


@functools.partial(jax.jit, static_argnames=("segment",))
def preference_entropy(state: RewardState, frames_0: jax.Array, frames_1: jax.Array,
                       segment: bool = False) -> jax.Array:
    """PEBBLE's entropy: mean over members of the Bernoulli entropy of ``P``, ``[...]``."""
    r0, r1 = predict(state, frames_0), predict(state, frames_1)
    if segment:
        r0, r1 = r0.sum(axis=-1), r1.sum(axis=-1)
    logits = r1 - r0
    p = jax.nn.sigmoid(logits)
    ent = -(p * jax.nn.log_sigmoid(logits) + (1.0 - p) * jax.nn.log_sigmoid(-logits))
    return ent.mean(axis=0)
