"""The fused GRU kernel alone: one layer's forward and backward pass at a population's sizes.

Times the kernel's own entry points (``fused_gru._kernel().forward`` / ``.backward``, no
autograd, no Python between the calls) on random windows and weights, by default as a
population of 32 3RL members calls them: 128 windows of 8 steps each, 17 inputs (dims 8:
observation, previous action and reward), 30 units (the context size), one torch thread. The
minimum over rounds of the mean of a few calls, forward and backward separately (without the
window's own gradient, as an update needs none)::

    .venv/bin/python benchmarks/gru_kernel.py
    .venv/bin/python benchmarks/gru_kernel.py --members 1 --windows 1028 --steps 15

For a before / after comparison run it alternately from two checkouts, e.g.
``PYTHONPATH=OLD/src .venv/bin/python benchmarks/gru_kernel.py`` with a ``git worktree`` of the
older commit at ``OLD`` (each source tree builds and caches its own kernel).
"""

from __future__ import annotations

import argparse
import time

import torch

from tacrl.models import fused_gru


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=32, help="weight sets M (32)")
    parser.add_argument("--windows", type=int, default=128, help="windows per member (128)")
    parser.add_argument("--steps", type=int, default=8, help="steps per window (8)")
    parser.add_argument("--inputs", type=int, default=17, help="features per step (17)")
    parser.add_argument("--units", type=int, default=30, help="hidden units (30)")
    parser.add_argument("--rounds", type=int, default=40, help="rounds, the minimum kept (40)")
    parser.add_argument("--calls", type=int, default=10, help="calls per round (10)")
    args = parser.parse_args()
    available, why = fused_gru.available()
    if not available:
        raise SystemExit(f"the fused GRU kernel does not build here: {why}")
    torch.set_num_threads(1)
    kernel = fused_gru._kernel()
    M, B, T, D, H = args.members, args.windows, args.steps, args.inputs, args.units
    g = torch.Generator().manual_seed(0)
    x = torch.randn(M, B, T, D, generator=g)
    w_ih = torch.randn(M, 3 * H, D, generator=g) * 0.2
    w_hh = torch.randn(M, 3 * H, H, generator=g) * 0.2
    b_ih, b_hh = (torch.randn(M, 3 * H, generator=g) * 0.1 for _ in range(2))
    states, saved, last = kernel.forward(x, w_ih, w_hh, b_ih, b_hh, True, True)
    grad_last = torch.randn_like(last)
    forward, backward = [], []
    for _ in range(args.rounds):
        start = time.perf_counter()
        for _ in range(args.calls):
            kernel.forward(x, w_ih, w_hh, b_ih, b_hh, True, True)
        middle = time.perf_counter()
        for _ in range(args.calls):
            kernel.backward(None, grad_last, w_ih, w_hh, states, saved, x, False)
        end = time.perf_counter()
        forward.append((middle - start) / args.calls)
        backward.append((end - middle) / args.calls)
    print(
        f"M {M}, {B} windows of {T} steps, {D} inputs, {H} units: "
        f"forward {min(forward) * 1e3:.3f} ms, backward {min(backward) * 1e3:.3f} ms"
    )


if __name__ == "__main__":
    main()
