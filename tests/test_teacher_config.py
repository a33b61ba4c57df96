"""The learned-reward run's configuration: teacher choice, schedule checks, slow oracles,
overlapping label sessions, and the label-accuracy table behind the paper's figure."""

import socket
import threading
import time

import numpy as np
import pytest

from rlvlmf_jax.oracle.base import EQUAL, FIRST, NO_PREFERENCE, SECOND, PairBatch
from rlvlmf_jax.oracle.teachers import Delayed, GTPreference, SimulatedVLM
from rlvlmf_jax.pebble.labelling import LabelPipeline
from rlvlmf_jax.run import analysis
from rlvlmf_jax.run import config as cfg
from rlvlmf_jax.run.teacher import TeacherConfig, make_teacher


class _Task:
    goal = "to balance the brown pole on the black cart to be upright"
    progress_range = 2.0


def _pairs(n, pa=0.0, pb=1.0):
    im = np.zeros((n, 8, 8, 3), np.uint8)
    return PairBatch(im, im + 1, np.full(n, pa), np.full(n, pb))


def test_learned_preset_resolves_with_every_section():
    c = cfg.resolve("cartpole", "learned", "cartpole_cpu")
    assert c.reward == "learned"
    assert c.pebble.budget == 400 and c.pebble.session_every == 1000
    assert c.oracle.kind == "simulated-vlm"
    paper = cfg.resolve("cartpole", "learned")  # configs/cartpole.toml: the paper's schedule
    assert (paper.pebble.queries_per_session, paper.pebble.session_every,
            paper.pebble.budget) == (50, 5000, 10000)


@pytest.mark.parametrize("override, words", [
    ({"pebble.session_every": "1500"}, "multiple of train.chunk_steps"),
    ({"oracle.kind": "psychic"}, "oracle.kind must be one of"),
    ({"oracle.epsilon": "2"}, "oracle.epsilon"),
    ({"oracle.colour": "red"}, "unknown config key 'oracle.colour'"),
    ({"pebble.query_method": "vibes"}, "pebble.query_method"),
])
def test_bad_learned_settings_are_one_line_errors(override, words):
    with pytest.raises(cfg.ConfigError) as err:
        cfg.resolve("cartpole", "learned", "cartpole_cpu", override)
    assert words in str(err.value) and "\n" not in str(err.value)


def test_gt_teacher_gets_its_noise_model():
    oracle = make_teacher(TeacherConfig(kind="gt", epsilon=1.0), _Task(), None)
    assert isinstance(oracle, GTPreference)
    out = oracle.label(_pairs(20))  # the second image is better; epsilon = 1 flips all
    assert np.all(out.labels == FIRST)
    exact = make_teacher(TeacherConfig(kind="gt"), _Task(), None)
    assert np.all(exact.label(_pairs(20)).labels == SECOND)
    equal = make_teacher(TeacherConfig(kind="gt", equal_threshold=0.5), _Task(), None)
    assert np.all(equal.label(_pairs(5, 0.0, 0.1)).labels == EQUAL)


def test_simulated_vlm_uses_the_tasks_progress_range():
    oracle = make_teacher(TeacherConfig(kind="simulated-vlm"), _Task(), None)
    assert isinstance(oracle, SimulatedVLM) and oracle.progress_range == 2.0
    # a gap of the whole range: mostly answered, mostly right (the paper's trend)
    labels = oracle.label(_pairs(2000, 0.0, 2.0)).labels
    assert np.mean(labels == SECOND) > 0.85 and np.mean(labels == NO_PREFERENCE) < 0.1


def test_mock_vlm_teacher_labels_over_http(tmp_path):
    oracle = make_teacher(TeacherConfig(kind="mock-vlm", mock_rule="second"), _Task(), tmp_path)
    try:
        out = oracle.label(_pairs(3))
    finally:
        oracle.close()
    assert list(out.labels) == [SECOND] * 3
    assert (tmp_path / "labels.sqlite").is_file()  # paid answers are cached in the run dir


def test_vlm_teacher_without_its_key_is_a_clear_error(monkeypatch):
    from rlvlmf_jax.oracle.config import OracleConfigError

    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with pytest.raises(OracleConfigError, match="OPENAI_API_KEY"):
        make_teacher(TeacherConfig(kind="vlm", backend="openai"), _Task(), None)


def test_a_learned_run_with_a_bad_teacher_fails_before_making_its_run_directory(
        tmp_path, monkeypatch, capsys):
    from rlvlmf_jax import cli

    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    for flags in (["--backend", "openai"], ["--oracle-config", str(tmp_path / "no.toml")]):
        out = tmp_path / "run"
        assert cli.main(["train", "cartpole", "--reward", "learned", "--oracle", "vlm",
                         *flags, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "run directory" not in err, err
        assert ("OPENAI_API_KEY" in err) or ("no oracle config file" in err), err
        assert not out.exists()


def test_an_oracle_config_files_settings_beat_the_sections_defaults(tmp_path):
    """--oracle vlm --oracle-config F: F's [oracle] table beats the teacher section's
    defaults; what the section sets (an override, a flag) beats F."""
    (tmp_path / "o.toml").write_text(f"""
[oracle]
max_in_flight = 2
prompt = "single_stage"
cache_path = "{tmp_path / 'shared.sqlite'}"
order_swap = true
""")

    def client(**section):
        oracle = make_teacher(TeacherConfig(kind="vlm", backend="vllm", **section), _Task(),
                              tmp_path / "run")
        oracle.close()
        return oracle.config

    from_file = client(config_file=str(tmp_path / "o.toml"))
    assert (from_file.max_in_flight, from_file.prompt, from_file.order_swap) \
        == (2, "single_stage", True)
    assert from_file.cache_path == str(tmp_path / "shared.sqlite")
    mine = client(config_file=str(tmp_path / "o.toml"), in_flight=5, cache=str(tmp_path / "m.sqlite"))
    assert (mine.max_in_flight, mine.prompt, mine.cache_path) \
        == (5, "single_stage", str(tmp_path / "m.sqlite"))
    plain = client()  # no file: the section's defaults
    assert (plain.max_in_flight, plain.prompt, plain.cache_path) \
        == (8, "two_stage", str(tmp_path / "run" / "labels.sqlite"))


@pytest.mark.parametrize("kind", ["vlm", "mock-vlm"])
def test_a_label_cache_that_is_not_a_database_is_a_one_line_error(tmp_path, kind):
    from rlvlmf_jax.oracle.config import OracleConfigError

    bad = tmp_path / "labels.sqlite"
    bad.write_bytes(b"not sqlite\n" * 100)
    with pytest.raises(OracleConfigError, match=f"label cache {bad} cannot be used: file is "
                                                "not a database"):
        make_teacher(TeacherConfig(kind=kind, backend="vllm"), _Task(), tmp_path)


def test_delayed_oracle_models_a_server_with_a_concurrency_limit():
    latency = 0.15
    slow = Delayed(GTPreference(), latency, in_flight=4)
    t0 = time.monotonic()
    out = slow.label(_pairs(10))  # 10 pairs on 4 slots: 3 rounds
    elapsed = time.monotonic() - t0
    assert np.all(out.labels == SECOND)
    assert 3 * latency - 0.01 <= elapsed < 3 * latency + 0.2
    # two sessions of 4 at once share the 4 slots: 2 rounds in all, not 1 and not 4
    t0 = time.monotonic()
    threads = [threading.Thread(target=slow.label, args=(_pairs(4),)) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert 2 * latency - 0.01 <= time.monotonic() - t0 < 2 * latency + 0.2


class _Scripted:
    """Answers session i after delays[i] seconds (a later session may finish first)."""

    def __init__(self, delays):
        self.delays, self.calls = list(delays), 0
        self.lock = threading.Lock()

    def label(self, pairs):
        with self.lock:
            delay, self.calls = self.delays[self.calls], self.calls + 1
        time.sleep(delay)
        return GTPreference().label(pairs)

    def close(self):
        pass


def _send(pipe, n_seeds=1, m=3, value=0.0):
    frames = {"x": np.full((n_seeds, m, 1), value, np.float32)}
    im = np.zeros((n_seeds, m, 4, 4, 3), np.uint8)
    return pipe.send(frames, frames, im, im, np.zeros((n_seeds, m)), np.ones((n_seeds, m)))


def test_sessions_overlap_but_come_back_in_order():
    pipe = LabelPipeline(_Scripted([0.3, 0.0]), budget=100, queries_per_session=3)
    try:
        _send(pipe, value=1.0)
        _send(pipe, value=2.0)
        time.sleep(0.1)  # the second session is done, the first is not
        assert pipe.collect() == []  # a later session never overtakes
        first, second = pipe.drain()
        assert first.frames_0["x"][0, 0, 0] == 1.0 and second.frames_0["x"][0, 0, 0] == 2.0
        assert pipe.sent_per_seed == 6
    finally:
        pipe.close()


def test_async_labels_enter_the_chunk_after_next_however_fast_the_oracle():
    """An instant oracle's labels are ready at the very next boundary, but come back
    only at the one after (they overlap one chunk): timing never decides where."""
    pipe = LabelPipeline(GTPreference(), budget=100, queries_per_session=3)
    try:
        pipe.collect()  # the boundary before the session is sent
        _send(pipe, value=1.0)
        time.sleep(0.1)  # long done
        assert pipe.collect() == [] and pipe.in_flight == 1
        (batch,) = pipe.collect()
        assert batch.frames_0["x"][0, 0, 0] == 1.0
    finally:
        pipe.close()
    sync = LabelPipeline(GTPreference(), budget=100, queries_per_session=3, synchronous=True)
    try:
        _send(sync, value=2.0)
        assert len(sync.collect()) == 1  # synchronous: the next chunk already
    finally:
        sync.close()


def test_a_tied_pair_counts_in_no_label_accuracy():
    """Equal GT progress has no right answer: the figure, the run's summary number and
    the per-session metric all leave such pairs out, so they agree."""
    import jax.numpy as jnp

    from rlvlmf_jax.pebble import preferences

    label = np.array([0.0, 0.0, 1.0, 1.0])  # three ties, then a right answer
    p0, p1 = np.zeros(4, np.float32), np.array([0, 0, 0, 0.5], np.float32)
    acc = analysis.accuracy_by_gap({"label": label, "progress_0": p0, "progress_1": p1},
                                   bins=2, progress_range=1.0)
    assert int(acc["ties"]) == 3 and acc["count"].tolist() == [0, 1]
    assert acc["correct"].tolist() == [0.0, 1.0]
    buffer = preferences.create({"qpos": jnp.zeros(1)}, capacity=4).replace(
        label=jnp.asarray(label, jnp.float32), progress_0=jnp.asarray(p0),
        progress_1=jnp.asarray(p1), count=jnp.int32(4))
    assert float(preferences.label_accuracy(buffer)["labels/accuracy"]) == 1.0


def test_label_accuracy_by_gap_matches_a_hand_count():
    table = {  # gaps 0.05, 0.05, 0.15, 0.95, 0.95 over a range of 1
        "label": np.array([1.0, -1.0, 0.0, 1.0, 0.5]),
        "progress_0": np.array([0.0, 0.0, 0.0, 0.0, 0.0]),
        "progress_1": np.array([0.05, 0.05, 0.15, 0.95, 0.95]),
    }
    acc = analysis.accuracy_by_gap(table, bins=10, progress_range=1.0)
    np.testing.assert_array_equal(acc["count"], [2, 1, 0, 0, 0, 0, 0, 0, 0, 2])
    assert int(acc["ties"]) == 0
    np.testing.assert_allclose(acc["correct"][[0, 1, 9]], [0.5, 0.0, 0.5])
    np.testing.assert_allclose(acc["incorrect"][[0, 1, 9]], [0.0, 1.0, 0.0])
    np.testing.assert_allclose(acc["no_preference"][[0, 1, 9]], [0.5, 0.0, 0.5])


def _closed_port() -> int:
    with socket.socket() as s:  # bound, then closed: nothing listens there now
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_vlm_run_whose_server_is_down_fails_in_one_line_before_its_run_directory(
        tmp_path, capsys):
    from rlvlmf_jax import cli

    out = tmp_path / "run"
    url = f"http://127.0.0.1:{_closed_port()}/v1"
    t0 = time.monotonic()
    assert cli.main(["train", "cartpole", "--reward", "learned", "--oracle", "vlm",
                     "--backend", "vllm", "--base-url", url, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert time.monotonic() - t0 < 30 and not out.exists()
    assert len(err.splitlines()) == 1 and f"cannot reach {url}" in err, err
    assert "oracle.probe=false" in err


def test_the_probe_passes_a_live_server_and_can_be_turned_off(monkeypatch):
    from rlvlmf_jax.oracle.mock_server import MockConfig, MockVLMServer
    from rlvlmf_jax.oracle.transport import FatalOracleError, probe
    from rlvlmf_jax.run.teacher import check_teacher

    server = MockVLMServer(MockConfig()).start()
    try:
        check_teacher(TeacherConfig(kind="vlm", backend="vllm", base_url=server.openai_url))
    finally:
        server.stop()
    dead = f"http://127.0.0.1:{_closed_port()}/v1"
    with pytest.raises(FatalOracleError, match="cannot reach"):
        check_teacher(TeacherConfig(kind="vlm", backend="vllm", base_url=dead))
    check_teacher(TeacherConfig(kind="vlm", backend="vllm", base_url=dead, probe=False))
    monkeypatch.setenv("HTTP_PROXY", "http://127.0.0.1:9")  # the proxy's job, not ours
    monkeypatch.delenv("NO_PROXY", raising=False)
    monkeypatch.delenv("no_proxy", raising=False)
    check_teacher(TeacherConfig(kind="vlm", backend="vllm", base_url=dead))
    with pytest.raises(FatalOracleError, match="no http"):
        probe("ftp://example.org/v1", 1.0)
    with pytest.raises(FatalOracleError, match="base_url"):
        probe("http://127.0.0.1:notaport/v1", 1.0)


def test_the_probe_bounds_a_name_lookup_that_hangs(monkeypatch):
    """``getaddrinfo`` takes no timeout; the probe gives up on it after its own."""
    from rlvlmf_jax.oracle import transport

    released = threading.Event()

    def stuck(*args, **kwargs):
        released.wait(10.0)  # the left-behind lookup ends quietly once the test is over
        return []

    monkeypatch.setattr(transport.socket, "getaddrinfo", stuck)
    t0 = time.monotonic()
    try:
        with pytest.raises(transport.FatalOracleError,
                           match="name lookup timed out after 0.3 s"):
            transport.probe("http://vlm.example.invalid:8000/v1", 0.3)
        assert time.monotonic() - t0 < 2.0
    finally:
        released.set()


def test_the_probe_tries_each_address_of_a_name(monkeypatch):
    """A name with several addresses (localhost: often ::1, then 127.0.0.1) reaches a
    server that listens on a later one, as socket.create_connection would."""
    from rlvlmf_jax.oracle import transport

    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        live, dead = server.getsockname()[1], _closed_port()
        stream = (socket.AF_INET, socket.SOCK_STREAM, 6, "")
        monkeypatch.setattr(transport.socket, "getaddrinfo", lambda *a, **k: [
            (*stream, ("127.0.0.1", dead)), (*stream, ("127.0.0.1", live))])
        transport._connect("vlm.example", 8000, 2.0)
        monkeypatch.setattr(transport.socket, "getaddrinfo",
                            lambda *a, **k: [(*stream, ("127.0.0.1", dead))])
        with pytest.raises(ConnectionRefusedError):
            transport._connect("vlm.example", 8000, 2.0)
