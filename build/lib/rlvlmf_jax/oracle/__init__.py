"""Oracles: whoever labels image pairs -- scripted teachers and VLMs over HTTP.

The interface (``Oracle``, ``PairBatch``, ``LabelBatch``) is numpy-only and imported
eagerly; everything else loads on first use, so ``import rlvlmf_jax.oracle`` stays
cheap and never imports JAX (the HTTP path must not: it runs beside a busy device).

    from rlvlmf_jax.oracle import VLMOracle, make_config, PairBatch
    oracle = VLMOracle(make_config(backend="gemini", cache_path="labels.sqlite"),
                       goal="to open the drawer")
    labels = oracle.label(PairBatch(images_a, images_b)).labels   # [N] int8 in {-1, 0, 1}
"""

from __future__ import annotations

import importlib

from rlvlmf_jax.oracle.base import (
    FIRST, NO_PREFERENCE, SECOND, BaseOracle, LabelBatch, Oracle, PairBatch, Reason, ScoreBatch,
    gt_labels,
)

_LAZY = {
    "VLMOracle": "vlm", "PairResult": "vlm",
    "OracleConfig": "config", "BackendConfig": "config", "ModelPrice": "config",
    "make_config": "config", "load_config_file": "config", "OracleConfigError": "config",
    "LabelCache": "cache", "LabelRecord": "cache",
    "FatalOracleError": "transport", "OracleError": "transport",
    "MockVLMServer": "mock_server", "MockConfig": "mock_server",
    "PreferenceDataset": "dataset", "ScoreDataset": "dataset", "load_dataset": "dataset",
    "load_score_dataset": "dataset", "export_dataset": "dataset", "import_dataset": "dataset",
    "save_label_set": "dataset",
    "write_report": "report", "report_from_cache": "report", "report_from_dataset": "report",
    "parse_label": "parse", "parse_score": "parse",
}

__all__ = ["FIRST", "NO_PREFERENCE", "SECOND", "BaseOracle", "LabelBatch", "Oracle",
           "PairBatch", "Reason", "ScoreBatch", "gt_labels", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"rlvlmf_jax.oracle.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'rlvlmf_jax.oracle' has no attribute {name!r}")
