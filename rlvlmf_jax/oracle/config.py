"""Oracle configuration: frozen dataclasses, named backends, TOML or JSON files.

A config file names backends and (optionally) prices and oracle settings::

    [oracle]                     # OracleConfig fields, all optional
    backend = "gpt4o"
    max_in_flight = 16

    [backends.gpt4o]             # BackendConfig fields; `name` is the table's key
    protocol = "openai"
    base_url = "https://api.openai.com/v1"
    model = "gpt-4o"
    api_key_env = "OPENAI_API_KEY"

    [prices."gpt-4o"]            # USD per million tokens, per model
    input_per_mtok = 2.5
    output_per_mtok = 10.0

Secrets never live here: a backend names the *environment variable* holding its key,
and the key is read only when a client is built (``resolve_api_key``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sqlite3
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rlvlmf_jax.oracle.prompts import PROMPTS

PROTOCOLS = ("openai", "gemini")
CACHE_SYNCS = ("normal", "full")


class OracleConfigError(ValueError):
    """A mistake in oracle settings (bad key, unknown backend, missing env var)."""


@dataclass(frozen=True)
class BackendConfig:
    """One model endpoint and how to talk to it."""

    name: str = "openai"
    """The name `--backend` and config files use for this endpoint."""
    protocol: str = "openai"
    """Wire protocol: "openai" (chat completions: OpenAI, vLLM, SGLang, Ollama, LM Studio)
    or "gemini" (Google's generateContent REST API)."""
    base_url: str = "https://api.openai.com/v1"
    """API root; "/chat/completions" or "/models/{model}:generateContent" is appended."""
    model: str = "gpt-4o"
    """Model that sees the images (analysis stage, single stage, score)."""
    label_model: str | None = None
    """Model for the text-only labelling stage; None means `model`. A cheaper text
    model works here: the stage only reads the analysis text (paper §4.1, footnote)."""
    api_key_env: str | None = "OPENAI_API_KEY"
    """Environment variable holding the API key; None or "" for servers without auth."""
    image_size: int | None = None
    """Longer image side in pixels sent to the model; None sends images as rendered."""
    image_format: str = "png"
    """"png" (lossless) or "jpeg" (smaller requests)."""
    jpeg_quality: int = 90
    """JPEG quality when image_format is "jpeg"."""
    image_detail: str | None = None
    """OpenAI's image "detail" ("low", "high", "auto"); None leaves it out."""
    max_tokens: int | None = 1024
    """Reply token cap per call; None leaves it to the server."""
    max_tokens_field: str = "max_tokens"
    """OpenAI field carrying max_tokens; newer OpenAI models want "max_completion_tokens"."""
    temperature: float | None = 0.0
    """Sampling temperature; None leaves it out (some reasoning models reject it)."""

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise OracleConfigError(f"backend {self.name!r}: protocol must be one of {PROTOCOLS}")
        if self.image_format not in ("png", "jpeg"):
            raise OracleConfigError(f"backend {self.name!r}: image_format must be png or jpeg")
        if not self.base_url.startswith(("http://", "https://")):
            raise OracleConfigError(f"backend {self.name!r}: base_url must start with http(s)://")
        for name in ("image_size", "max_tokens"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise OracleConfigError(f"backend {self.name!r}: {name} must be >= 1 (or "
                                        f"unset), got {getattr(self, name)}")


@dataclass(frozen=True)
class ModelPrice:
    """What a model costs, for the per-session cost estimate."""

    model: str
    """Model name exactly as sent in requests."""
    input_per_mtok: float = 0.0
    """USD per million prompt (input) tokens."""
    output_per_mtok: float = 0.0
    """USD per million completion (output, including reasoning) tokens."""


def _check_seconds(config: Any, positive: tuple[str, ...], non_negative: tuple[str, ...]) -> None:
    """Finite durations (NaN fails every comparison, so it is refused too)."""
    for name in positive + non_negative:
        value = getattr(config, name)
        low_ok = value > 0 if name in positive else value >= 0
        if not (low_ok and value < math.inf):
            sign = ">" if name in positive else ">="
            raise OracleConfigError(f"{name} must be finite and {sign} 0 s, got {value}")


@dataclass(frozen=True)
class OracleConfig:
    """How the VLM oracle asks, how hard it tries, and what it may spend."""

    backend: BackendConfig = field(default_factory=BackendConfig)
    """The endpoint to query."""
    prompt: str = "two_stage"
    """"two_stage" (the paper's method), "single_stage" (its ablation) or "score"."""
    order_swap: bool = False
    """Ask (a, b) and (b, a) and keep a label only when both orders agree (2x queries)."""
    max_in_flight: int = 8
    """Pairs being labelled at once; each holds at most one HTTP request open."""
    requests_per_minute: float | None = None
    """Cap on HTTP requests per minute across all threads (retries count); None = none."""
    max_queries: int | None = None
    """Hard cap on pair queries sent to the model this process (cache hits are free);
    pairs past it get -1 with reason "budget"."""
    connect_timeout_s: float = 10.0
    """Seconds to open a connection."""
    timeout_s: float = 120.0
    """Seconds to wait for a reply once connected (a hung server counts as a failure)."""
    max_retries: int = 6
    """Retries per HTTP call on 429, 5xx, timeouts, resets and malformed replies."""
    backoff_base_s: float = 1.0
    """First retry delay; it doubles each retry."""
    backoff_max_s: float = 60.0
    """Largest backoff delay."""
    jitter: float = 0.5
    """Fraction of each backoff delay drawn at random, so threads do not retry in step."""
    max_retry_after_s: float = 300.0
    """Longest Retry-After the client will honour."""
    max_failures_in_a_row: int = 16
    """Queries in a row that end with no answer (retries exhausted, or rejected) before
    the oracle stops with ``FatalOracleError``: a dead server or a wrong URL then ends
    the run in about a minute, instead of spending its whole label budget on -1s.
    Any answered query resets the count; 0 never stops."""
    cache_path: str | None = None
    """SQLite label cache; None keeps no cache (every run pays again)."""
    store_images: bool = True
    """Keep the encoded images in the cache, for reports and dataset export."""
    cache_sync: str = "normal"
    """"normal": a committed label survives the process dying (SIGKILL, OOM); "full":
    also an OS crash or power cut, at the cost of an fsync per commit."""
    log_path: str | None = None
    """JSONL file getting one line per labelling session (counts, tokens, cost)."""
    prices: tuple[ModelPrice, ...] = ()
    """Per-model prices for the cost estimate; models without a price cost "unknown"."""
    seed: int | None = None
    """Seed for the retry jitter (tests); None draws from the OS."""

    def __post_init__(self) -> None:
        if self.prompt not in PROMPTS:
            raise OracleConfigError(f"prompt must be one of {PROMPTS}, got {self.prompt!r}")
        if self.max_in_flight < 1:
            raise OracleConfigError("max_in_flight must be >= 1")
        if self.max_retries < 0:
            raise OracleConfigError("max_retries must be >= 0")
        if self.max_failures_in_a_row < 0:
            raise OracleConfigError("max_failures_in_a_row must be >= 0 (0: never stop)")
        if self.max_queries is not None and self.max_queries < 0:
            raise OracleConfigError(f"max_queries must be >= 0 (or unset), got {self.max_queries}")
        _check_seconds(self, positive=("connect_timeout_s", "timeout_s"),
                       non_negative=("backoff_base_s", "backoff_max_s", "max_retry_after_s"))
        if self.requests_per_minute is not None and not 0 < self.requests_per_minute < math.inf:
            raise OracleConfigError(f"requests_per_minute must be finite and > 0 (or unset), "
                                    f"got {self.requests_per_minute}")
        if not 0.0 <= self.jitter <= 1.0:
            raise OracleConfigError(f"jitter must be in [0, 1], got {self.jitter}")
        if not isinstance(self.cache_sync, str) or self.cache_sync.lower() not in CACHE_SYNCS:
            raise OracleConfigError(f"cache_sync must be one of {CACHE_SYNCS}, got "
                                    f"{self.cache_sync!r}")

    def price_of(self, model: str) -> ModelPrice | None:
        return next((p for p in self.prices if p.model == model), None)


PRESETS: dict[str, BackendConfig] = {
    "openai": BackendConfig(),
    "gemini": BackendConfig(
        name="gemini",
        protocol="gemini",
        base_url="https://generativelanguage.googleapis.com/v1beta",
        model="gemini-2.5-flash",
        api_key_env="GEMINI_API_KEY",
    ),
    "vllm": BackendConfig(
        name="vllm", base_url="http://127.0.0.1:8000/v1", model="Qwen/Qwen2.5-VL-7B-Instruct",
        api_key_env=None,
    ),
    "ollama": BackendConfig(
        name="ollama", base_url="http://127.0.0.1:11434/v1", model="qwen2.5vl:7b", api_key_env=None
    ),
}


_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")
_KIND_NAMES = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def _typed(where: str, name: str, kind: Any, value: Any) -> Any:
    """``value`` as the field type ``kind`` (bool, int, float, str, or one of them or
    None), read as ``rlvlmf_jax.run.config`` reads config values: "false" is False, "0"
    a number where a number is due, "none" is None where None is allowed, 2.5 is no
    integer and 5 no string (a one-line ``OracleConfigError``). Other kinds (a backend,
    prices) pass as they are: their own classes check them."""
    args = typing.get_args(kind)
    if type(None) in args:
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            return None
        kind = next(a for a in args if a is not type(None))
    if kind not in _KIND_NAMES:
        return value
    if (kind is bool and isinstance(value, bool)) or (kind is str and isinstance(value, str)):
        return value
    if kind is bool and isinstance(value, str) and value.lower() in _TRUE + _FALSE:
        return value.lower() in _TRUE
    if kind is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if kind in (int, float) and not isinstance(value, bool):
        try:
            number = float(value.replace("_", "")) if isinstance(value, str) else float(value)
        except (TypeError, ValueError):
            number = None
        if number is not None and (kind is float or number.is_integer()):
            return kind(number)
    raise OracleConfigError(f"{where}: {name} expects {_KIND_NAMES[kind]}, got {value!r}")


def _checked(cls, raw: dict[str, Any], where: str) -> dict[str, Any]:
    """``raw`` with every key a field of ``cls`` and every value of its field's type."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - names)
    if unknown:
        raise OracleConfigError(f"{where}: unknown key(s) {unknown}; valid: {sorted(names)}")
    hints = typing.get_type_hints(cls)
    return {k: _typed(where, k, hints[k], v) for k, v in raw.items()}


def _build(cls, raw: dict[str, Any], where: str, **extra):
    try:
        return cls(**{**_checked(cls, raw, where), **extra})
    except TypeError as err:
        raise OracleConfigError(f"{where}: {err}") from None


@dataclass(frozen=True)
class ConfigFile:
    """What a config file holds, parsed and checked."""

    backends: dict[str, BackendConfig]
    """Named backends (presets included, file entries override them)."""
    prices: tuple[ModelPrice, ...] = ()
    """Per-model prices."""
    oracle: dict[str, Any] = field(default_factory=dict)
    """Raw [oracle] settings, applied by `make_config`."""


def load_config_file(path: str | os.PathLike | None) -> ConfigFile:
    """Reads a .toml or .json oracle config (None gives the built-in presets only)."""
    if path is None:
        return ConfigFile(dict(PRESETS))
    path = Path(path)
    if not path.is_file():
        raise OracleConfigError(f"no oracle config file {path}")
    try:  # UnicodeDecodeError is a ValueError
        text = path.read_text()
        raw = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as err:
        raise OracleConfigError(f"{path}: cannot parse: {err}") from None
    unknown = sorted(set(raw) - {"oracle", "backends", "prices"})
    if unknown:
        raise OracleConfigError(f"{path}: unknown section(s) {unknown}")
    backends = dict(PRESETS)
    for name, table in raw.get("backends", {}).items():
        base = dataclasses.asdict(backends.get(name, BackendConfig()))
        base.update(table)
        base["name"] = name
        backends[name] = _build(BackendConfig, base, f"{path}: backends.{name}")
    prices = tuple(
        _build(ModelPrice, table, f"{path}: prices.{m}", model=m)
        for m, table in raw.get("prices", {}).items()
    )
    return ConfigFile(backends, prices, _checked(OracleConfig, raw.get("oracle", {}),
                                                 f"{path}: oracle"))


def make_config(
    file: ConfigFile | None = None,
    backend: str | None = None,
    backend_overrides: dict[str, Any] | None = None,
    **oracle_overrides: Any,
) -> OracleConfig:
    """Combines a config file, a backend name and overrides (None values are ignored).

    Precedence: explicit overrides > the file's [oracle] table > defaults.
    """
    file = file or load_config_file(None)
    settings = {**file.oracle, **{k: v for k, v in oracle_overrides.items() if v is not None}}
    name = backend or settings.pop("backend", None) or "openai"
    settings.pop("backend", None)
    if name not in file.backends:
        raise OracleConfigError(f"unknown backend {name!r}; known: {sorted(file.backends)}")
    chosen = file.backends[name]
    changes = {k: v for k, v in (backend_overrides or {}).items() if v is not None}
    if changes:
        chosen = _build(BackendConfig, {**dataclasses.asdict(chosen), **changes}, f"backend {name}")
    return _build(OracleConfig, settings, "oracle settings", backend=chosen, prices=file.prices)


@contextlib.contextmanager
def cache_errors(path: str | os.PathLike | None):
    """Turns SQLite's refusal of the label cache at ``path`` (not a database, damaged,
    locked) into a one-line ``OracleConfigError`` naming the file. Wrap where a cache
    is opened: ``with cache_errors(path): LabelCache(path)``."""
    try:
        yield
    except sqlite3.DatabaseError as err:
        raise OracleConfigError(f"label cache {path} cannot be used: {err}") from None


def resolve_api_key(backend: BackendConfig) -> str | None:
    """Reads the backend's key from its environment variable (never from anywhere else)."""
    if not backend.api_key_env:
        return None
    key = os.environ.get(backend.api_key_env, "").strip()
    if not key:
        raise OracleConfigError(
            f"backend {backend.name!r} reads its API key from ${backend.api_key_env}, "
            "which is not set (set it, or set api_key_env to \"\" for a server without auth)"
        )
    return key
