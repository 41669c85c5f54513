"""Test-session settings shared by every test module."""

import os

import torch

# Under pytest-xdist (``make test`` runs one worker per core), each worker computes on one
# thread: two workers with a thread per core each would oversubscribe the cores, and the small
# networks the tests train are dispatch-bound, so one thread costs them little.
if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
