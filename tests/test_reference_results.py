"""Speed-ups must not change results: short fixed-seed runs against recorded numbers.

Every case below is a whole run (``Runner``) of a small config; its evaluation and training
tables are compared with ``tests/data/reference_results.json``, recorded with the code before
the single-run speed-ups of ``benchmarks/README.md`` (git 7523f3c); the three GRU cases were
re-recorded after the leaner GRU recurrence, a stated change of numerics (at most 2.1e-6
relative on their logged quantities, 6e-9 on returns), and again when the fused GRU kernel
became the default (``3rl`` against ``3rl-python-gru``, which keeps the written-out
recurrence's numbers: at most 2.1e-6 relative, 1.8e-9 on returns). The three fused-kernel cases
(``3rl``, ``3rl-sequential``, ``mtl-rnn``) were re-recorded on an AVX2 EPYC (so they carry its
fingerprint) when the kernel's backward pass began to sum the weight gradients itself, in
fixed units of 64 windows (at most 2.1e-6 relative from the numbers before, which an AVX-512
Xeon had recorded). On the machine kind that
recorded them (same
CPU model, instruction set level and torch version) they must agree bit for bit. Elsewhere the
matrix kernels may take other code paths and round differently, which a few hundred updates
amplify; there the tables must agree to ``rtol=1e-3`` (a real change of the computation, such
as a wrong gradient, moves them by far more).

The two transformer cases were re-recorded (on an AVX2 EPYC, so they carry that machine's
fingerprint) when the encoder's layers were written out for ``vmap``: without dropout the
numbers moved by float rounding only (the written-out layer agrees with
``nn.TransformerEncoder`` to about 4e-7 on its output); with dropout the masks are drawn in
another order (the last layer draws them for the newest token alone), so that case's random
stream changed. They were re-recorded once more (same machine kind) when the last layer's
newest token became a contiguous copy before its query projection (``F.linear`` then adds the
bias inside the matmul, as a population's batched linear layer does): float rounding only, at
most 2.6e-6 relative on the logged quantities, 1.6e-8 on returns. And once more (same machine
kind) when attention became products and sums instead of batched matmuls (faster for windows
of a few steps): float rounding only, at most 2.4e-6 relative on the logged quantities, 1.4e-8
on returns. The ``er-tx`` case was re-recorded (same machine kind) when dropout's masks began
to come from a hashed counter (:mod:`tacrl.models.dropout`) seeded from the agent's own
generator instead of ``bernoulli_`` on the global one: a new random stream, so new numbers;
``er-tx-no-dropout`` did not move.

Every case was re-recorded on an AVX2 EPYC (so all carry its fingerprint now) when the twin
critic's Q-value layer became products and a sum instead of a matmul of one output column
(``layers.EnsembleScalarLinear``): float rounding only, at most 2.9e-6 relative on the logged
quantities and 9.3e-8 on returns against the numbers before (those of the cases an AVX-512 Xeon
had recorded include that machine's own rounding).

Every case was re-recorded on an AVX-512 AMD EPYC (family 26; so all carry its fingerprint
now) when the parameter-movement entropy began to sum the gradient the optimiser step takes in
(``AgentTable.applied``) instead of one read back from Adam's first moment: only the two
entropy columns moved, by at most 2.6e-7 relative (both recorded on that machine, the code
before and after); every other number is the same bit for bit.

The two transformer cases were re-recorded (same machine kind) when the front of the encoder's
layer became a C++ kernel (:mod:`tacrl.models.fused_attention`: the same masks, its own order of
sums): float rounding only, at most 2.3e-6 relative on the logged quantities and 3.2e-9 on
returns; and again when its backward pass began to sum the weight gradients as products of rows
(``rows_dot``): at most 2.2e-6 and 4.2e-9.

Every case was re-recorded (same machine kind) when the actor's and critics' trunk MLPs became a
C++ kernel (``layers.fused_trunk``, ``model.trunk_kernel: auto``; its own order of sums): float
rounding only, at most 4.2e-6 relative on the logged quantities and 8.9e-8 on returns. The new
``er-python-trunk`` case keeps the torch ops: its numbers are the ``er`` case's from before,
bit for bit. Every case but the three that keep the torch trunks or heads (``er-python-trunk``,
``er-mh``, ``er-tamh``) was re-recorded (same machine kind) when the heads' linear layers (the
actor's mean and log-std, the twin critic's Q-values) became the trunk kernel's last layer
(``forward_with_output``): float rounding only, at most 3.3e-6 relative on the logged
quantities and 2.0e-7 on returns. Every case but ``er-python-trunk`` was re-recorded (same
machine kind) when the actor's tanh-Gaussian sample became a C++ kernel
(``kernels/sample.cpp``, with ``model.trunk_kernel``; its own exp, log and tanh): float
rounding only, at most 2.4e-6 relative on the logged quantities and 1.8e-7 on returns. Every
case but ``er-python-trunk`` was re-recorded (same machine kind) when the kernels' matmul
(``rows_matmul`` in ``kernels/gru_cells.cpp``) began to compute a row's last entries, fewer
than a vector register, in one masked register instead of one at a time (which rounded their
multiply-adds otherwise): float rounding only, at most 3.2e-6 relative on the logged
quantities and 2.1e-7 on returns. The two transformer cases were re-recorded (same machine
kind) when the linear layers after the encoder's fused front (the output projection, the
feed-forward block, the context) became the trunk kernel's (``layers.fused_linear``): float
rounding only, at most 5.9e-6 relative on the logged quantities and 3.5e-9 on returns.

Re-record (only for a deliberate change of numerics, stated in the commit)::

    TACRL_RECORD_REFERENCE=1 .venv/bin/python -m pytest tests/test_reference_results.py

or only some cases, which then carry this machine's fingerprint of their own::

    TACRL_RECORD_REFERENCE=er-tx,er-tx-no-dropout .venv/bin/python -m pytest \
        tests/test_reference_results.py
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import torch

from tacrl.config import RunConfig
from tacrl.runner import Runner

REFERENCE = Path(__file__).parent / "data" / "reference_results.json"
# "1": record every case; a comma-separated list of case names: record only those.
RECORD = os.environ.get("TACRL_RECORD_REFERENCE", "")

# name: (method, config changes "section.field" or "field": value)
CASES: dict[str, tuple[str, dict[str, Any]]] = {
    "finetuning": ("finetuning", {}),
    "er": ("er", {}),
    # the torch ops of the trunks (the default runs the fused trunk kernel)
    "er-python-trunk": ("er", {"model.trunk_kernel": "python"}),
    "er-sequential-clipped": ("er", {"sac.update_order": "sequential", "sac.max_grad_norm": 1.0}),
    "er-mh": ("er-mh", {}),
    "er-tamh": ("er-tamh", {}),
    "er-taskid": ("er-taskid", {}),
    "3rl": ("3rl", {}),
    "3rl-sequential": ("3rl", {"sac.update_order": "sequential"}),
    # the written-out recurrence (the default runs the fused GRU kernel)
    "3rl-python-gru": ("3rl", {"model.gru_kernel": "python"}),
    "er-tx": ("er-tx", {}),
    # without dropout the actor loss reuses the critic's transformer context
    "er-tx-no-dropout": ("er-tx", {"model.tx_dropout": 0.0}),
    "mtl-rnn": ("mtl-rnn", {}),
    "independent": ("independent", {}),
    # the paper's training analyses every 40 steps: gradient conflict and movement entropy
    "er-diagnostics": ("er", {"diagnostics_every": 40}),
}


def _config(method: str, changes: dict[str, Any]) -> RunConfig:
    # Not shared with the other tests' small configs: the recorded numbers depend on every value.
    cfg = RunConfig(method=method, total_steps=240, seed=3)
    cfg.benchmark.num_tasks, cfg.benchmark.dims = 3, 2
    cfg.benchmark.episode_length = 30
    cfg.eval.every, cfg.eval.episodes = 80, 1
    cfg.sac.warmup_steps, cfg.sac.burnin_steps = 30, 40
    cfg.sac.batch_size = 32
    cfg.model.hidden_sizes = [16, 16]
    cfg.model.history_length = 3
    cfg.log_every = 20
    cfg.checkpoint_every = 0
    cfg.torch_threads = 1  # the kernels' rounding depends on it; other tests change it
    for path, value in changes.items():
        *section, name = path.split(".")
        setattr(getattr(cfg, section[0]) if section else cfg, name, value)
    return cfg


def _tables(name: str) -> dict[str, dict[str, list[float]]]:
    method, changes = CASES[name]
    result = Runner(_config(method, changes), progress=False).run()
    out = {}
    for table_name, table in (("metrics", result.metrics), ("train", result.train)):
        numeric = table.select_dtypes("number")
        out[table_name] = {col: [float(v) for v in numeric[col]] for col in numeric.columns}
    return out


def fingerprint() -> dict[str, str]:
    """What decides the kernels' rounding: the CPU (model name, family / model numbers and a
    hash of its feature flags: a virtual machine may show one generic name for several
    generations), torch's instruction set level and the torch build."""
    cpu = {"model name": platform.processor(), "cpu family": "", "model": "", "flags": ""}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() in cpu and not cpu[key.strip()]:
                cpu[key.strip()] = value.strip()
            if not line.strip():
                break  # the first processor is enough
    except OSError:
        pass
    flags = hashlib.sha256(" ".join(sorted(cpu["flags"].split())).encode()).hexdigest()[:16]
    return {
        "cpu": cpu["model name"],
        "family_model": f"{cpu['cpu family']}/{cpu['model']}",
        "flags_sha256": flags,
        "capability": torch.backends.cpu.get_cpu_capability(),
        "torch": torch.__version__,
    }


def _reference() -> dict[str, Any]:
    return json.loads(REFERENCE.read_text())


@pytest.fixture(scope="module")
def recorded() -> dict[str, Any]:
    if RECORD == "1":
        data = {"fingerprint": fingerprint(), "cases": {name: _tables(name) for name in CASES}}
        REFERENCE.write_text(json.dumps(data, indent=1) + "\n")
    elif RECORD:
        data = _reference()
        for name in RECORD.split(","):
            if name not in CASES:
                raise ValueError(f"TACRL_RECORD_REFERENCE: unknown case {name!r}")
            data["cases"][name] = _tables(name)
            data.setdefault("case_fingerprints", {})[name] = fingerprint()
        REFERENCE.write_text(json.dumps(data, indent=1) + "\n")
    return _reference()


@pytest.mark.parametrize("name", list(CASES))
def test_short_runs_give_the_recorded_numbers(name: str, recorded: dict[str, Any]) -> None:
    expected = recorded["cases"][name]
    actual = _tables(name)
    # A case re-recorded alone carries the fingerprint of the machine that recorded it.
    exact = (
        recorded.get("case_fingerprints", {}).get(name, recorded["fingerprint"]) == fingerprint()
    )
    for table_name, columns in expected.items():
        assert list(actual[table_name]) == list(columns), f"{table_name} columns changed"
        for col, values in columns.items():
            got = np.asarray(actual[table_name][col], dtype=float)
            want = np.asarray(values, dtype=float)
            where = f"{name}: {table_name}.{col}"
            if exact:
                np.testing.assert_array_equal(got, want, err_msg=where)
            else:
                np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-5, err_msg=where)


def test_the_reference_covers_every_case() -> None:
    assert set(_reference()["cases"]) == set(CASES)
    assert pd.Series(list(CASES)).is_unique
