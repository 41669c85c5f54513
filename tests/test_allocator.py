"""The runner's glibc malloc settings: freed blocks stay in the process (no page faults when the
next step allocates the same sizes again), unless disabled or set by the user."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
    reason="the settings apply to glibc's malloc only",
)

# Builds a Runner (as every run, population and sweep worker does), then counts the page faults
# of an allocation pattern like a training step's: blocks of several MiB freed together and
# allocated again the next step (twenty 8 MiB blocks; the first two steps are left out).
_PROBE = """
import json, resource, torch
from tacrl.allocator import keep_freed_memory
from tacrl.config import RunConfig
from tacrl.runner import Runner

cfg = RunConfig(method="finetuning", total_steps=10)
cfg.benchmark.num_tasks, cfg.benchmark.dims = 2, 2
Runner(cfg, out_dir=None, progress=False)

def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt

def step():
    blocks = [torch.ones(2 << 20) for _ in range(20)]
    del blocks

step()
step()
before = faults()
for _ in range(3):
    step()
print(json.dumps({"outcome": keep_freed_memory(), "faults": (faults() - before) / 3}))
"""


def _probe(**env: str) -> dict:
    environment = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    environment.update(env)
    done = subprocess.run(
        [sys.executable, "-c", _PROBE], env=environment, capture_output=True, text=True, check=True
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_a_runner_keeps_freed_memory_in_the_process() -> None:
    # Without the settings the probe faults, by how much depends on where small allocations
    # land in the heap (glibc trims the heap's top only above the highest block in use): about
    # 41,000 faults per step in most processes (the whole 160 MiB again), 683 in one CI run.
    # The most of three processes must show it, or the probe would show nothing.
    defaults = [_probe(TACRL_KEEP_FREED_MEMORY="0") for _ in range(3)]
    assert all(d["outcome"] == "disabled" for d in defaults)
    default = max(d["faults"] for d in defaults)
    assert default >= 300, defaults
    kept = _probe()
    assert kept["outcome"] == "applied"
    assert kept["faults"] <= 0.1 * default, (kept, defaults)


def test_the_users_own_malloc_settings_stand() -> None:
    assert _probe(MALLOC_TRIM_THRESHOLD_="131072")["outcome"] == "user settings"
