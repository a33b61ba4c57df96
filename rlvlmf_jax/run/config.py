"""Run configuration: frozen dataclasses, TOML presets, ``key=value`` overrides.

A ``RunConfig`` holds the top-level choices (task, reward source, steps, seeds) and
one section per part: ``sac`` (:class:`~rlvlmf_jax.sac.SACConfig`), ``train``
(:class:`~rlvlmf_jax.sac.TrainConfig`), ``eval`` and ``log``. Every field carries a
docstring (the string literal under it); :func:`field_docs` reads them back.

Resolution order: dataclass defaults (the authors' MetaWorld values), then a preset
(``configs/NAME.toml``, see :func:`config_dirs`; by default the one named after the
task, when it exists; a preset's ``base = "NAME"`` applies preset NAME first), then
``section.field=value`` overrides from the command line. Unknown keys and bad values
raise ``ConfigError`` with a one-line message.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import os
import textwrap
import tomllib
import types
import typing
from pathlib import Path
from typing import Any

from rlvlmf_jax.pebble.core import PebbleConfig, check_schedule
from rlvlmf_jax.run.logger import write_atomically
from rlvlmf_jax.run.teacher import TeacherConfig
from rlvlmf_jax.sac.config import SACConfig
from rlvlmf_jax.sac.training import EVAL_INITIAL_STATES, TrainConfig

# The presets shipped with the package (configs/ installed as rlvlmf_jax.configs).
CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
if not CONFIG_DIR.is_dir():  # an editable install: the repository's configs/
    CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"
REWARDS = ("gt", "sparse", "learned")
_LEARNED_ONLY = ("pebble.", "oracle.")


def unused_by(reward: str) -> tuple[str, ...]:
    """Key prefixes of the sections a run with this reward never reads: a GT or sparse
    run has no teacher and no preference schedule (it stores the preset's, unused)."""
    return () if reward == "learned" else _LEARNED_ONLY


def config_dirs() -> list[Path]:
    """Where named presets are looked up, in order: ``$RLVLMF_CONFIG_DIR``,
    ``./configs``, then the presets installed with the package."""
    dirs = [os.environ.get("RLVLMF_CONFIG_DIR"), Path.cwd() / "configs", CONFIG_DIR]
    out: list[Path] = []
    for d in dirs:
        if d and Path(d).is_dir() and Path(d).resolve() not in [p.resolve() for p in out]:
            out.append(Path(d))
    return out


def find_preset(name: str) -> Path | None:
    for d in config_dirs():
        if (d / f"{name}.toml").is_file():
            return d / f"{name}.toml"
    return None


class ConfigError(ValueError):
    """A bad key or value in a preset or an override (one line)."""


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    episodes: int = 10
    """Evaluation episodes per seed, deterministic policy, random initial states."""
    every: int = 10_000
    """Environment steps per seed between evaluations (at the first chunk boundary at
    or after each multiple); the end of the run is always evaluated. 0: only the end."""

    initial_states: str = "random"
    """random: evaluation episodes start from randomised initial states (MetaWorld:
    object and goal poses over MetaWorld's ranges, even when training uses the paper's
    fixed poses); training: from the training distribution."""

    def validate(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"eval.episodes must be >= 1, got {self.episodes}")
        if self.initial_states not in EVAL_INITIAL_STATES:
            raise ValueError(f"eval.initial_states must be one of "
                             f"{', '.join(EVAL_INITIAL_STATES)}, got {self.initial_states!r}")
        if self.every < 0:
            raise ValueError(f"eval.every must be >= 0, got {self.every}")


@dataclasses.dataclass(frozen=True)
class LogConfig:
    checkpoint_every: int = 50_000
    """Environment steps per seed between checkpoints (at chunk boundaries); the end of
    the run is always saved. 0: only the end."""
    keep_checkpoints: int = 2
    """Checkpoints kept on disk (the newest ones)."""
    progress: bool = True
    """Show a progress bar (env steps/s, ETA) on stderr."""
    tensorboard: bool = True
    """Write TensorBoard event files under RUN_DIR/tb next to metrics.jsonl."""

    def validate(self) -> None:
        if self.checkpoint_every < 0:
            raise ValueError("log.checkpoint_every must be >= 0")
        if self.keep_checkpoints < 1:
            raise ValueError("log.keep_checkpoints must be >= 1")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    task: str = "cartpole"
    """Registered task name (`rlvlmf tasks` lists them)."""
    reward: str = "gt"
    """Reward the learner trains on: gt (the task's dense reward), sparse (1 on the
    steps where the task's success test holds) or learned (RL-VLM-F: a reward model
    fitted to the oracle's preference labels, see the pebble and oracle sections)."""
    steps: int = 1_000_000
    """Environment steps per seed (all num_envs environments together)."""
    seeds: int = 1
    """Independent runs trained together as one vmapped program."""
    seed: int = 0
    """Base random seed; run i of a multi-seed run uses fold_in(PRNGKey(seed), i)."""
    random_initial_states: bool = False
    """Train from randomised initial states: the MetaWorld tasks then draw object and
    goal poses over MetaWorld's ranges at every reset instead of the paper's fixed ones
    (the other tasks always start from random states and ignore it)."""
    preset: str = ""
    """Preset the values started from (informational; set by the loader)."""
    env: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Constructor arguments of the task, e.g. env.partner_refresh=2 for cloth-fold or
    env.n=20 for a smaller cloth (`help(envs.task_class(TASK))` lists them; a value is
    read as TOML: 2, 0.5, true, [1.0, 0.9, 0.3], else a string)."""
    sac: SACConfig = SACConfig()
    """SAC learner hyperparameters."""
    train: TrainConfig = TrainConfig()
    """Environment interaction and update schedule."""
    eval: EvalConfig = EvalConfig()
    """Evaluation schedule."""
    log: LogConfig = LogConfig()
    """Logging and checkpoints."""
    pebble: PebbleConfig = PebbleConfig()
    """reward=learned: feedback schedule, reward model, PEBBLE pre-training."""
    oracle: TeacherConfig = TeacherConfig()
    """reward=learned: who labels the pairs."""

    def validate(self) -> None:
        if self.reward not in REWARDS:
            raise ValueError(f"reward must be one of {', '.join(REWARDS)}, got {self.reward!r}")
        if self.seeds < 1:
            raise ValueError(f"seeds must be >= 1, got {self.seeds}")
        if not 0 <= self.seed < 2**32:  # what a jax.random key holds
            raise ValueError(f"seed must be in [0, 2**32), got {self.seed}")
        for section in (self.sac, self.train, self.eval, self.log, self.pebble, self.oracle):
            section.validate()
        if self.env:
            check_env_args(self.task, self.env)
        chunk = self.train.chunk_steps  # >= 1 now
        if self.steps < chunk or self.steps % chunk:
            raise ValueError(
                f"steps ({self.steps}) must be a positive multiple of train.chunk_steps "
                f"({chunk})"
            )
        if self.reward == "learned":
            check_schedule(self.train, self.pebble)


# ---------------------------------------------------------------------------- parsing
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(key: str, kind: Any, value: Any) -> Any:
    """``value`` (a string from the command line or a TOML value) as type ``kind``."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(key, inner[0], value)
    if origin is tuple:
        if isinstance(value, str):
            text = value.strip().strip("[]()")
            value = [v for v in text.replace(",", " ").split() if v]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} expects a list, got {value!r}")
        return tuple(_coerce(key, args[0], v) for v in value)
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
            return False
        raise ConfigError(f"{key} expects true or false, got {value!r}")
    if kind is int:
        if isinstance(value, bool):
            raise ConfigError(f"{key} expects an integer, got {value!r}")
        if isinstance(value, int):
            return value
        try:
            as_float = float(str(value).replace("_", ""))
        except ValueError:
            raise ConfigError(f"{key} expects an integer, got {value!r}") from None
        if not as_float.is_integer():
            raise ConfigError(f"{key} expects an integer, got {value!r}")
        return int(as_float)
    if kind is float:
        if isinstance(value, bool):
            raise ConfigError(f"{key} expects a number, got {value!r}")
        try:
            return float(str(value).replace("_", "")) if isinstance(value, str) else float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key} expects a number, got {value!r}") from None
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} expects a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported type {kind}")


def apply(config: Any, updates: dict[str, Any], prefix: str = "") -> Any:
    """A copy of the dataclass ``config`` with dotted ``updates`` applied."""
    hints = _hints(type(config))
    nested: dict[str, dict[str, Any]] = {}
    flat: dict[str, Any] = {}
    for key, value in updates.items():
        head, _, rest = key.partition(".")
        if head not in hints:
            known = ", ".join(f.name for f in dataclasses.fields(config))
            raise ConfigError(f"unknown config key {prefix + key!r} (known: {known})")
        if typing.get_origin(hints[head]) is dict:  # free keys: the task's arguments
            flat[head] = {**flat.get(head, getattr(config, head)),
                          **_free_keys(prefix + key, rest, value)}
            continue
        is_section = dataclasses.is_dataclass(hints[head])
        if is_section and rest:
            nested.setdefault(head, {})[rest] = value
        elif is_section and isinstance(value, dict):
            nested.setdefault(head, {}).update(value)
        elif is_section or rest:
            raise ConfigError(f"config key {prefix + key!r} is a section, not a value")
        else:
            flat[head] = _coerce(prefix + key, hints[head], value)
    for head, sub in nested.items():
        flat[head] = apply(getattr(config, head), sub, prefix=f"{prefix}{head}.")
    return dataclasses.replace(config, **flat)


def _free_keys(key: str, rest: str, value: Any) -> dict[str, Any]:
    """``env.NAME=value`` (a command-line string read as a TOML value) or a whole
    ``[env]`` table, as ``{NAME: value}``."""
    if not rest:
        if not isinstance(value, dict):
            raise ConfigError(f"config key {key!r} is a table of arguments, not a value")
        return dict(value)
    if "." in rest:
        raise ConfigError(f"config key {key!r}: an argument name has no dots")
    return {rest: literal(value) if isinstance(value, str) else value}


def literal(text: str) -> Any:
    """``text`` read as a TOML value (``2``, ``0.5``, ``true``, ``[1.0, 0.9]``), else the
    string itself: how a task argument is read from the command line."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def check_env_args(task: str, env: dict[str, Any]) -> None:
    """A one-line ConfigError for an ``env`` key the task's constructor does not take
    (its values are checked when the task is built)."""
    from rlvlmf_jax import envs

    try:
        cls = envs.task_class(task)
    except KeyError:
        return  # the unknown task is reported by itself
    params = inspect.signature(cls.__init__).parameters
    takes = [n for n, p in params.items() if n not in ("self", "randomize")
             and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    for name in env:
        if name == "randomize":
            raise ConfigError("env.randomize: set random_initial_states instead")
        if name not in takes:
            raise ConfigError(f"env.{name}: {task} takes no such argument (it takes: "
                              f"{', '.join(takes) or 'none'})")


# The run's identity is chosen by arguments, never by an override: ``task=drawer-open``
# would train drawer-open with the preset looked up for the TASK argument.
_NOT_OVERRIDES = {
    "task": "the TASK argument (a sweep: its tasks list)",
    "reward": "--reward (a sweep: its methods)",
    "preset": "--config PRESET (a sweep: its [presets] table)",
}


def check_overrides(overrides: dict[str, Any]) -> None:
    """Refuses the top-level keys that only arguments may set (one-line ``ConfigError``)."""
    for key in overrides:
        if key in _NOT_OVERRIDES:
            raise ConfigError(f"{key!r} is not an override: set it with {_NOT_OVERRIDES[key]}")


def parse_overrides(items: list[str]) -> dict[str, str]:
    """``["sac.batch_size=256", ...]`` -> ``{"sac.batch_size": "256", ...}``."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"override {item!r} is not of the form section.key=value")
        out[key.strip()] = value.strip()
    return out


def preset_path(name_or_path: str) -> Path:
    """A preset file: a path, or a name in ``configs/`` (``cartpole`` ->
    ``configs/cartpole.toml``)."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    found = find_preset(name_or_path)
    if found is not None:
        return found
    if path.suffix in (".toml", ".json") or len(path.parts) > 1:
        raise ConfigError(f"no config file {name_or_path}")
    names = {p.stem for d in config_dirs() for p in d.glob("*.toml")}
    known = ", ".join(sorted(names)) or "none found"
    raise ConfigError(f"no preset {name_or_path!r} (a TOML file, or one of: {known})")


def load_preset(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:  # resolve() names the file
        raise ConfigError(f"not valid TOML: {err}") from None


def preset_layers(path: Path, _chain: tuple[Path, ...] = ()) -> list[tuple[Path, dict[str, Any]]]:
    """``(file, values)`` of the preset at ``path`` and of those it builds on, base first.

    A top-level ``base = "NAME"`` (not a config key) names a preset applied before the
    file's own values, recursively: NAME.toml next to the file, else :func:`preset_path`.
    """
    key = path.resolve()
    if key in _chain:
        cycle = " -> ".join(p.stem for p in (*_chain, key))
        raise ConfigError(f"{path}: preset base cycle: {cycle}")
    try:
        values = load_preset(path)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    if "base" not in values:
        return [(path, values)]
    base = values.pop("base")
    if not isinstance(base, str) or not base.strip():
        raise ConfigError(f"{path}: base expects a preset name, got {base!r}")
    sibling = path.parent / (base if base.endswith(".toml") else f"{base}.toml")
    try:
        base_path = sibling if sibling.is_file() else preset_path(base)
    except ConfigError as err:
        raise ConfigError(f"{path}: base: {err}") from None
    return [*preset_layers(base_path, (*_chain, key)), (path, values)]


def resolve(
    task: str,
    reward: str = "gt",
    preset: str | None = None,
    overrides: dict[str, Any] | None = None,
) -> RunConfig:
    """Defaults, then the preset (default: the one named after the task, if any), then
    the overrides (never ``task``, ``reward`` or ``preset``: the arguments set those);
    validated."""
    check_overrides(overrides or {})
    config = RunConfig(task=task, reward=reward)
    if preset is None and find_preset(task) is not None:
        preset = task
    if preset:
        path = preset_path(preset)
        for layer, values in preset_layers(path):
            try:
                check_overrides(values)  # a preset's task= or reward= would be dropped
                config = apply(config, values)
            except ConfigError as err:
                raise ConfigError(f"{layer}: {err}") from None
        # the file named, not its bases: re-resolving a saved run looks it up by this
        config = dataclasses.replace(config, task=task, reward=reward, preset=path.stem)
    config = apply(config, overrides or {})
    return validated(config)


def validated(config: RunConfig) -> RunConfig:
    try:
        config.validate()
    except ValueError as err:
        raise ConfigError(str(err)) from None
    return config


# ---------------------------------------------------------------------------- files
def to_dict(config: Any) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(config)))


def from_dict(data: dict[str, Any]) -> RunConfig:
    return validated(apply(RunConfig(), data))


def save(config: RunConfig, path: Path, extra: dict[str, Any] | None = None) -> None:
    """Writes the resolved config (plus ``extra`` under ``"_about"``) as JSON, atomically
    (a resume rewrites it: a crash then leaves the old file or the new one). The config
    holds no secrets: API keys live in the environment, never here."""
    data = to_dict(config)
    if extra:
        data["_about"] = extra
    write_atomically(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def load(path: Path) -> RunConfig:
    """A run's saved config. A damaged or foreign file is a one-line ConfigError that
    names it, never a traceback or a config half made of defaults."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"{path} is not a readable run config: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path} is not a run config (not a JSON object)")
    data.pop("_about", None)
    try:
        config = from_dict(data)
    except (ConfigError, ValueError, TypeError) as err:
        raise ConfigError(f"{path}: {err}") from None
    try:
        check_task(config.task)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    return config


def check_task(task: str) -> None:
    """A one-line ConfigError unless ``task`` is registered."""
    from rlvlmf_jax import envs

    if task not in envs.names():
        raise ConfigError(f"unknown task {task!r}; known tasks: {', '.join(envs.names())}")


def diff(a: RunConfig, b: RunConfig, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two configs."""
    out = []
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if dataclasses.is_dataclass(va):
            out += diff(va, vb, f"{prefix}{f.name}.")
        elif va != vb:
            out.append(f"{prefix}{f.name}")
    return out


def field_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}`` from the string literals under a dataclass's fields."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def describe(cls: type = RunConfig, prefix: str = "") -> list[str]:
    """One line per configurable key with its default and docstring (for --help)."""
    lines = []
    docs = field_docs(cls)
    defaults = cls()
    for f in dataclasses.fields(cls):
        value = getattr(defaults, f.name)
        if dataclasses.is_dataclass(value):
            lines += describe(type(value), f"{prefix}{f.name}.")
        else:
            lines.append(f"{prefix}{f.name} = {value!r}: {docs.get(f.name, '')}")
    return lines
