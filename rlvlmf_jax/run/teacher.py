"""Which teacher labels a learned-reward run, as one config section (``oracle.*``).

``oracle.kind`` picks it:

* ``gt`` -- :class:`~rlvlmf_jax.oracle.teachers.GTPreference`, B-Pref's scripted teacher
  (perfect by default; ``beta``, ``epsilon``, ``gamma``, ``skip_threshold`` and
  ``equal_threshold`` add its noise models);
* ``simulated-vlm`` -- :class:`~rlvlmf_jax.oracle.teachers.SimulatedVLM`, offline, with
  the paper's VLM error profile (accuracy rising with the progress gap);
* ``mock-vlm`` -- the real HTTP client against the bundled mock server started on
  loopback (the whole VLM path, no network, no key; the mock's answers follow
  ``mock_rule``, not the task);
* ``vlm`` -- a real VLM: ``backend`` (openai, gemini, vllm, ollama, or one named in
  ``config_file``), ``model``, ``base_url``, ``api_key_env``; the key itself is read
  from that environment variable and never written anywhere.

``latency_s`` with ``in_flight`` delays every session as an oracle answering each pair
after ``latency_s`` seconds, ``in_flight`` pairs at a time, would (benchmarks).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

KINDS = ("gt", "simulated-vlm", "mock-vlm", "vlm")


@dataclasses.dataclass(frozen=True)
class TeacherConfig:
    kind: str = "simulated-vlm"
    """Who labels the pairs: gt | simulated-vlm | mock-vlm | vlm."""
    synchronous: bool = False
    """Wait for every session's labels before the next chunk (tests); by default they
    are made while the next chunk trains and enter at the boundary after it (later
    only if the teacher is still busy then)."""
    seed: int = 0
    """Seed of the scripted teachers' randomness (the run's seed is added)."""
    beta: float = math.inf
    """gt: rationality of B-Pref's stochastic teacher (inf: always the better one)."""
    epsilon: float = 0.0
    """gt: probability a label is flipped."""
    gamma: float = 1.0
    """gt: myopic discount over a segment's frames (1: none)."""
    skip_threshold: float = -math.inf
    """gt: no label when both frames' progress is below this."""
    equal_threshold: float = 0.0
    """gt: answer "equal" when the progress gap is below this (0: never)."""
    progress_range: float = 0.0
    """simulated-vlm: span of the task's progress the gap is divided by (0: the task's
    own, 1 when it declares none)."""
    progress_start: float = 0.0
    """VLM-Score's simulated teacher: the progress that scores 0, so a score is
    (progress - progress_start) / progress_range (a task whose progress is minus a
    distance starts below 0)."""
    latency_s: float = 0.0
    """Extra seconds each pair takes (benchmarks of a slow oracle); 0: none."""
    in_flight: int = 8
    """Pairs answered at once, with latency_s and for the VLM clients."""
    backend: str = ""
    """vlm: backend name (openai, gemini, vllm, ollama, or one in config_file)."""
    config_file: str = ""
    """vlm: TOML/JSON oracle config with named backends, prices and [oracle] settings;
    these beat this section's defaults (prompt, in_flight, cache), not values set here."""
    model: str = ""
    """vlm: model that sees the images (empty: the backend's)."""
    base_url: str = ""
    """vlm: API root (empty: the backend's)."""
    api_key_env: str = ""
    """vlm: environment variable holding the API key (empty: the backend's)."""
    probe: bool = True
    """vlm: before the run starts, check that base_url's host accepts a connection (a
    dead server or a wrong URL fails in one line at once, not at the first session)."""
    prompt: str = "two_stage"
    """vlm/mock-vlm: two_stage (the paper's) or single_stage (its ablation)."""
    cache: str = ""
    """vlm/mock-vlm: SQLite label cache (empty: RUN_DIR/labels.sqlite); a rerun or a
    resumed run never pays for the same pair twice."""
    score_noise: float = 0.2
    """pebble.feedback=score with simulated-vlm: std of the noise on each 0-1 score."""
    score_unsure: float = 0.1
    """pebble.feedback=score with simulated-vlm: share of images given no score."""
    mock_rule: str = "random"
    """mock-vlm: the mock server's verdict rule (first, second, none, brighter, darker,
    random)."""

    def validate(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"oracle.kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if not 0 <= self.latency_s < math.inf or self.in_flight < 1:  # NaN fails too
            raise ValueError("oracle.latency_s must be finite and >= 0 and oracle.in_flight >= 1")
        from rlvlmf_jax.oracle.mock_rules import RULES

        if self.mock_rule not in RULES:
            raise ValueError(f"oracle.mock_rule must be one of {', '.join(RULES)}, got "
                             f"{self.mock_rule!r}")
        try:  # B-Pref's noise settings follow the teacher's own rules
            self.noise()
        except ValueError as err:
            raise ValueError(f"oracle.{err}") from None
        if not self.score_noise >= 0 or not 0.0 <= self.score_unsure <= 1.0:
            raise ValueError("oracle.score_noise must be >= 0 and oracle.score_unsure in [0, 1]")
        if not math.isfinite(self.progress_start):
            raise ValueError(f"oracle.progress_start must be finite, got {self.progress_start}")
        if not 0 <= self.progress_range < math.inf:
            raise ValueError(f"oracle.progress_range must be finite and >= 0, got "
                             f"{self.progress_range}")
        if self.prompt not in ("two_stage", "single_stage"):
            raise ValueError(f"oracle.prompt must be two_stage or single_stage, got {self.prompt!r}")

    def noise(self):
        """The gt teacher's B-Pref noise model (its constructor checks the values)."""
        from rlvlmf_jax.oracle import teachers

        return teachers.NoiseModel(beta=self.beta, gamma=self.gamma, epsilon=self.epsilon,
                                   skip_threshold=self.skip_threshold,
                                   equal_threshold=self.equal_threshold)


class _MockOracle:
    """The VLM client talking to a mock server it owns (closed together)."""

    def __init__(self, client, server):
        self._client, self._server = client, server

    def __getattr__(self, name: str):  # label, submit, score, stats: the client's
        return getattr(self._client, name)

    def close(self) -> None:
        try:
            self._client.close()
        finally:
            self._server.stop()


def make_teacher(config: TeacherConfig, task: Any, run_dir: Path | None, seed: int = 0,
                 feedback: str = "preference"):
    """The oracle ``config`` describes, for ``task`` (goal text, progress range).

    ``feedback="score"`` (the VLM-Score baseline) gives an oracle with ``score(images,
    progress)``: gt and simulated-vlm become :class:`SimulatedScore` (noise-free for gt),
    mock-vlm and vlm the VLM client with the score prompt."""
    from rlvlmf_jax.oracle import teachers

    if feedback == "score":
        return _score_teacher(config, task, run_dir, seed)
    if config.kind == "gt":
        oracle = teachers.GTPreference(config.noise(), seed=config.seed + seed)
    elif config.kind == "simulated-vlm":
        span = progress_span(config, task)
        oracle = teachers.SimulatedVLM(progress_range=span, seed=config.seed + seed)
    else:
        oracle = _vlm_teacher(config, task, run_dir)
    if config.latency_s > 0:
        oracle = teachers.Delayed(oracle, config.latency_s, config.in_flight)
    return oracle


def _score_teacher(config: TeacherConfig, task: Any, run_dir: Path | None, seed: int):
    from rlvlmf_jax.oracle import teachers

    if config.latency_s > 0:
        raise ValueError("oracle.latency_s is not supported with pebble.feedback=score")
    if config.kind in ("mock-vlm", "vlm"):
        return _vlm_teacher(config, task, run_dir, prompt="score")
    span = progress_span(config, task)
    noisy = config.kind == "simulated-vlm"
    return teachers.SimulatedScore(span, noise=config.score_noise if noisy else 0.0,
                                   unsure=config.score_unsure if noisy else 0.0,
                                   seed=config.seed + seed, progress_start=config.progress_start)


def _vlm_teacher(config: TeacherConfig, task: Any, run_dir: Path | None,
                 prompt: str | None = None):
    from rlvlmf_jax.oracle import config as oc
    from rlvlmf_jax.oracle.vlm import VLMOracle

    if config.kind == "mock-vlm":
        from rlvlmf_jax.oracle.mock_server import MockConfig, MockVLMServer

        given, defaults = _settings(config, run_dir, prompt)
        settings = {**defaults, **given}
        server = MockVLMServer(MockConfig(answer=config.mock_rule)).start()
        backend = oc.BackendConfig(name="mock", base_url=server.openai_url, model="mock-vlm",
                                   api_key_env=None)
        try:
            with oc.cache_errors(settings["cache_path"]):
                client = VLMOracle(oc.OracleConfig(backend=backend, **settings), task.goal)
        except BaseException:
            server.stop()
            raise
        return _MockOracle(client, server)
    oracle_config = _vlm_config(config, run_dir, prompt)
    with oc.cache_errors(oracle_config.cache_path):
        return VLMOracle(oracle_config, task.goal)


def progress_span(config: TeacherConfig, task: Any) -> float:
    """The span GT progress gaps are measured in: ``oracle.progress_range``, else the
    task's own, else 1 (the simulated teachers and the label-accuracy figure share it)."""
    return config.progress_range or float(getattr(task, "progress_range", 1.0))


_FIELD_OF = {"prompt": "prompt", "max_in_flight": "in_flight", "cache_path": "cache"}


def _settings(config: TeacherConfig, run_dir: Path | None, prompt: str | None):
    """The OracleConfig settings this section gives, split in two: those set (a value
    other than the section's default, or the ``prompt`` a feedback kind needs), which
    beat an ``oracle.config_file``'s [oracle] table, and the defaults, which it beats."""
    cache = config.cache or (str(run_dir / "labels.sqlite") if run_dir is not None else None)
    values = {"prompt": config.prompt, "max_in_flight": config.in_flight, "cache_path": cache}
    default = TeacherConfig()
    given = {k: v for k, v in values.items()
             if getattr(config, _FIELD_OF[k]) != getattr(default, _FIELD_OF[k])}
    if prompt:
        given["prompt"] = prompt
    return given, {k: v for k, v in values.items() if k not in given}


def _vlm_config(config: TeacherConfig, run_dir: Path | None, prompt: str | None = None):
    """The VLM client's config: the section's settings it sets, then the config file's
    [oracle] table and backends, then the section's defaults."""
    from rlvlmf_jax.oracle import config as oc

    file = oc.load_config_file(config.config_file or None)
    given, defaults = _settings(config, run_dir, prompt)
    settings = {**{k: v for k, v in defaults.items() if k not in file.oracle}, **given}
    overrides = {"model": config.model, "base_url": config.base_url,
                 "api_key_env": config.api_key_env}
    return oc.make_config(file, config.backend or None,
                          backend_overrides={k: v or None for k, v in overrides.items()},
                          **settings)


def check_teacher(config: TeacherConfig, feedback: str = "preference") -> None:
    """Raises what :func:`make_teacher` would (a missing config file, an unknown
    backend, an unset API key) without starting anything, and, for a real VLM with
    ``probe`` on, :class:`~rlvlmf_jax.oracle.transport.FatalOracleError` when its server
    takes no connection: a run checks this before it creates its run directory."""
    from rlvlmf_jax.oracle import config as oc

    if config.kind == "vlm":
        from rlvlmf_jax.oracle.transport import probe

        prompt = "score" if feedback == "score" else None
        vlm = _vlm_config(config, None, prompt)
        oc.resolve_api_key(vlm.backend)
        if config.probe:
            probe(vlm.backend.base_url, vlm.connect_timeout_s)
