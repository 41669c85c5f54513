"""The tanh-Gaussian sample kernel against torch's ops: an actor's action and log-probability.

Times ``kernels/sample.cpp`` (``Actor.sample`` with ``model.trunk_kernel``) and the torch ops
``Actor.sample`` runs without it (clamp, exp, the noise product, tanh, the Gaussian's and the
squash correction's terms and their sums), on ``[members, samples, actions]`` operands with the
mean and log-std as the two halves of one head output (as the actor passes them), forward alone
(the next action of the critic's target, without gradients) and forward with the backward pass
(the actor loss), alternately in one process; the minimum over rounds of one call each. By
default at a population's sizes (32 members, 128 samples, 8 actions: dims 8), a single run's
and 128 members::

    .venv/bin/python benchmarks/sample_kernel.py --threads 1
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from tacrl.models.networks import _squashed_sample, squashed_sample_ops
from trunk_kernel import best_ms, prepare

CASES = [(32, 128, 8), (1, 128, 8), (128, 128, 8)]  # members, samples, actions


def time_case(members: int, samples: int, actions: int, rounds: int) -> list[float]:
    """ms of the torch ops' and the kernel's forward pass, then of both with the backward."""
    generator = torch.Generator().manual_seed(0)
    out = torch.randn(members, samples, 2 * actions, generator=generator).requires_grad_()
    noise = torch.randn(members, samples, actions, generator=generator)
    upstream = [torch.randn(members, samples, actions), torch.randn(members, samples)]

    def forward(sample: Callable[..., tuple[Tensor, Tensor]]) -> Callable[[], object]:
        def call() -> object:
            with torch.no_grad():
                return sample(*out.chunk(2, dim=-1), noise)

        return call

    def backward(sample: Callable[..., tuple[Tensor, Tensor]]) -> Callable[[], object]:
        def call() -> object:
            action, log_prob = sample(*out.chunk(2, dim=-1), noise)
            return torch.autograd.grad([action, log_prob], [out], upstream)

        return call

    samplers = [squashed_sample_ops, _squashed_sample]
    calls = [forward(s) for s in samplers] + [backward(s) for s in samplers]
    times = [float("inf")] * 4
    for _ in range(2):  # alternately, twice: the machine drifts
        times = [min(t, best_ms(c, rounds // 2)) for t, c in zip(times, calls, strict=True)]
    return times


def main() -> None:
    args = prepare(__doc__.splitlines()[0])
    print("members  samples  actions   forward torch / kernel    fwd+bwd torch / kernel")
    for members, samples, actions in CASES:
        t = time_case(members, samples, actions, args.rounds)
        print(
            f"{members:7d} {samples:8d} {actions:8d}   "
            f"{t[0]:7.3f} / {t[1]:7.3f} ({t[0] / t[1]:.2f}x)  "
            f"{t[2]:7.3f} / {t[3]:7.3f} ({t[2] / t[3]:.2f}x)"
        )


if __name__ == "__main__":
    main()
