"""``rlvlmf eval RUN_DIR``: evaluate a run's last checkpoint, draw its episodes and
its learning curve.

Writes ``RUN_DIR/eval/``: ``results.json`` (per-seed return and success rate, mean
and standard error), ``episodes.gif`` (deterministic-policy episodes of one seed, side
by side, drawn by the task's renderer from the stored physics states) and
``learning_curve.png`` (evaluation return and success rate against env steps, mean
with a standard-error band, from ``metrics.jsonl``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import jax
import numpy as np

from rlvlmf_jax._compile import jit_fast_compile
from rlvlmf_jax.run import config as cfg
from rlvlmf_jax.run import loop, rollouts
from rlvlmf_jax.run.checkpoint import Checkpointer
from rlvlmf_jax.run.images import save_gif
from rlvlmf_jax.run.logger import read, summarize
from rlvlmf_jax.sac import rollout


def load_policy(run_dir: Path, step: int | None = None):
    """``(config, trainer, sac states [S], step)`` from a run's checkpoint (the newest
    one unless ``step``), without reading the replay buffers."""
    config = cfg.load(run_dir / "config.json")
    trainer, abstract = _trainer_and_abstract_state(config)
    ckpt = Checkpointer(run_dir / "checkpoints", keep=config.log.keep_checkpoints)
    try:
        if step is None:
            restored = ckpt.restore_latest(abstract, items=("state",), set_aside=False)
            if restored is None:
                raise cfg.ConfigError(f"{run_dir} has no checkpoint yet")
            step, state, _ = restored
        else:
            if step not in ckpt.all_steps():
                raise cfg.ConfigError(f"{run_dir} has no checkpoint at step {step}")
            state, _ = ckpt.restore(step, abstract, items=("state",))
    finally:
        ckpt.close()
    return config, trainer, state.seeds.sac, step


def _trainer_and_abstract_state(config: cfg.RunConfig):
    if config.reward == "learned":
        from rlvlmf_jax.run import learned

        algo = learned.make_algo(config)
        return algo.trainer, learned.abstract_state(algo, config)
    trainer = loop.make_trainer(config)
    return trainer, loop.abstract_state(trainer, config)


def evaluate_run(run_dir: Path, episodes: int | None = None, step: int | None = None) -> dict:
    config, trainer, sac, step = load_policy(run_dir, step)
    episodes = episodes or config.eval.episodes
    ev = trainer.evaluate_jit(sac, loop.eval_key(config, step), episodes,
                              config.eval.initial_states)
    out: dict[str, Any] = {"step": step, "episodes": episodes}
    for key, values in jax.device_get(ev).items():
        mean, stderr, per_seed = summarize(values)
        out[key] = {"mean": mean, "stderr": stderr, "per_seed": per_seed}
    return out


def episode_frames(
    run_dir: Path, seed_index: int = 0, episodes: int = 4, size: int | None = None,
    show_hidden: bool = True,
) -> tuple[np.ndarray, float]:
    """uint8 ``[T + 1, size, episodes * size, 3]`` episodes side by side, and the task's
    seconds per step. ``show_hidden``: draw the geoms the VLM's images leave out (the
    MetaWorld gripper); a video is for people, and without the gripper a policy that has
    not yet moved the object shows a still picture."""
    config, trainer, sac, step = load_policy(run_dir)
    if not 0 <= seed_index < config.seeds:
        raise cfg.ConfigError(f"--seed-index must be in [0, {config.seeds})")
    one = jax.tree.map(lambda x: x[seed_index], sac)
    key = jax.random.fold_in(loop.eval_key(config, step), seed_index)
    task = trainer.eval_task(config.eval.initial_states)
    rollout_fn = jit_fast_compile(lambda s, k: rollout.eval_rollout(task, s, k, episodes, True))
    r = rollout_fn(one, key)
    size = size or getattr(task, "vlm_image_size", 128)
    try:
        # [T + 1, E, H, W, 3], a few time steps per call: a whole episode in one is GBs
        images = np.array(rollouts.render_over_time(task, r.frames, size, episodes,
                                                    show_hidden=show_hidden))
    except (NotImplementedError, AttributeError, TypeError, ValueError) as err:
        raise RenderError(f"the task's renderer failed ({type(err).__name__}: {err})") from err
    alive = np.asarray(r.alive) > 0  # [T, E]
    for t in range(1, images.shape[0]):  # an episode that ended holds its last frame
        images[t, ~alive[t - 1]] = images[t - 1, ~alive[t - 1]]
    t, e, h, w, c = images.shape
    tiled = images.transpose(0, 2, 1, 3, 4).reshape(t, h, e * w, c)
    return tiled, float(getattr(task, "dt", 0.05))


class RenderError(RuntimeError):
    """The task could not draw its frames (e.g. no renderer for this task yet)."""


def plot_learning_curve(metrics_path: Path, path: Path) -> list[str]:
    """Draws the run's curves into ``path``; returns the problems: a missing log draws
    nothing, an empty one an empty figure. Skipped lines (a killed run's torn last
    line) are said on stderr by ``read`` and are no problem."""
    if not metrics_path.is_file():
        return [f"no learning curve: {metrics_path} does not exist"]
    records = read(metrics_path)
    _draw_curves(records, path)
    if not records:
        return [f"the learning curve is empty: {metrics_path} holds no metric records"]
    return []


def _draw_curves(records: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("eval/return", "eval return"),
        ("eval/success_rate", "eval success rate"),
        ("train/episode_return", "train episode return"),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6))
    for ax, (key, title) in zip(axes, panels):
        rows = [r for r in records if r.get(key) is not None]
        if rows:
            x = np.array([r["step"] for r in rows], float)
            y = np.array([r[key] for r in rows], float)
            se = np.array([r.get(f"{key}/stderr") or 0.0 for r in rows], float)
            ax.plot(x, y, "o-", markersize=3)
            ax.fill_between(x, y - se, y + se, alpha=0.3)
        ax.set_title(title)
        ax.set_xlabel("env steps per seed")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run_eval(
    run_dir: Path,
    episodes: int | None = None,
    gif: bool = True,
    gif_episodes: int = 4,
    seed_index: int = 0,
    size: int | None = None,
    show_hidden: bool = True,
) -> tuple[dict, list[str]]:
    """Everything ``rlvlmf eval`` does; returns the results and problems met.
    ``show_hidden``: as :func:`episode_frames` (False: the GIF as the VLM sees it)."""
    out_dir = run_dir / "eval"
    out_dir.mkdir(exist_ok=True)
    results = evaluate_run(run_dir, episodes)
    (out_dir / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    problems = plot_learning_curve(run_dir / "metrics.jsonl", out_dir / "learning_curve.png")
    if gif:
        try:
            frames, dt = episode_frames(run_dir, seed_index, gif_episodes, size, show_hidden)
        except RenderError as err:
            problems.append(f"no GIF: {err}")
        else:
            save_gif(out_dir / "episodes.gif", frames, dt)
    return results, problems


def format_results(results: dict) -> str:
    lines = [f"step {results['step']}, {results['episodes']} episodes per seed"]
    for key in ("eval/success_rate", "eval/return"):
        r = results[key]
        seeds = " ".join("nan" if not math.isfinite(v) else f"{v:.3g}" for v in r["per_seed"])
        lines.append(f"{key}: {r['mean']:.4g} ± {r['stderr']:.2g}  (seeds: {seeds})")
    return "\n".join(lines)
