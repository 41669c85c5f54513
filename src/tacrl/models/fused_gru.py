"""The fused GRU layer: a C++ kernel for the GRU encoder's recurrence, built on first use.

Why: an 8-step GRU over a batch of 128 windows is a chain of ~60 small ops forward and as many
autograd nodes backward; on a CPU their per-op overhead, not their arithmetic, is the cost of a
3RL update (``benchmarks/README.md``). The kernel runs one layer's forward as two small
register-blocked matmuls (the step's input and hidden projections) and one vectorised pass of
the gate arithmetic per time step, and its backward as one autograd node with the same
structure in reverse, each step's weight gradients added up by the same matmul.

What it computes: ``nn.GRU``'s equations (gates r, z, n; ``b_hn`` inside ``r * (W_hn h + b_hn)``)
from a zero state, to rounding (about 1e-7; ``tanh`` is evaluated as ``1 - 2 / (1 + e^{2a})``
and the exponentials by the kernel's own vectorised polynomial, saturated beyond float's range,
NaN-propagating; tested against ``nn.GRU`` to 1e-5, for inputs up to 1e30). Results
are deterministic: no atomics, members split over threads never share outputs. With fewer
members than threads (a single run), the forward pass splits each member's windows into column
chunks on separate threads where that pays (from about 128 windows at context 30), and a
window's arithmetic is the same whatever chunk holds it; the backward pass runs in fixed units
of 64 windows, each summing its own weight gradients, added up in unit order. So the bits do
not depend on the thread count (tested).

How: the kernel works on ``M`` weight sets at once (``[M, ...]`` tensors). A single run passes
one weight set without the leading ``M`` (read as ``M = 1``), through the kernel's own C++
autograd node (``forward_autograd``). A population's loss (``vmap`` with autograd outside it)
passes its members as ``M`` to that node (:func:`~tacrl.models.layers.over_members`); under
other torch.func transforms (per-sample gradients, ``vmap(grad(...))``) the Python
``autograd.Function``'s ``vmap`` rule folds the vmapped dimension into ``M``, and the backward
pass is itself a Function with a ``vmap`` rule. Either way a population member runs exactly
the arithmetic it runs alone.

Building: ``torch.utils.cpp_extension.load`` compiles the sources in ``kernels/`` (the GRU
layer, the replay window gather of :mod:`tacrl.buffers`, the dropout masks of
:mod:`tacrl.models.dropout`, the per-sample heads and the transformer's attention front of
:mod:`tacrl.models.fused_attention`) with the system's C++ compiler and ``ninja`` (a
dependency), about 1.5 minutes once per machine on 2 cores, into ``~/.cache/tacrl/kernels``
(``TACRL_KERNEL_CACHE`` to move it), keyed by the sources, the flags (which follow the CPU's
vector extension, so a cache shared between different machines does not load code a CPU
cannot run), torch and Python. Where it cannot be built (no C++ compiler),
:func:`available` says why and the encoder falls back to the written-out recurrence
(``model.gru_kernel: auto``) or stops with that reason (``fused``).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path
from types import ModuleType
from typing import Any

import torch
from torch import Tensor

from tacrl.config import GRU_KERNELS
from tacrl.models.layers import in_members_vmap, over_members

_SOURCES = Path(__file__).with_name("kernels")
_SOURCE_FILES = (
    "gru.cpp",
    "gru_cells.cpp",
    "windows.cpp",
    "dropout.cpp",
    "heads.cpp",
    "attention.cpp",
    "trunk.cpp",
    "sample.cpp",
)

# Compiler flags per torch CPU capability (what torch itself dispatches to on this CPU).
_ARCH_FLAGS = {
    "AVX512": [
        "-mavx512f",
        "-mavx512dq",
        "-mavx512vl",
        "-mavx512bw",
        "-mavx2",
        "-mfma",
        "-mprefer-vector-width=512",
    ],
    "AVX2": ["-mavx2", "-mfma"],
}


_MODULE = "tacrl_fused_gru"


def _cache_root() -> Path:
    """Where built kernels are kept: ``TACRL_KERNEL_CACHE``, else
    ``$XDG_CACHE_HOME/tacrl/kernels`` (``~/.cache/tacrl/kernels``)."""
    if "TACRL_KERNEL_CACHE" in os.environ:
        return Path(os.environ["TACRL_KERNEL_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "tacrl" / "kernels"


def _openmp_flags() -> list[str]:
    """``-fopenmp`` where torch runs its threads with OpenMP on Linux: ``at::parallel_for`` is
    then a header template whose ``#pragma omp parallel`` is compiled into the kernel itself,
    so without the flag the kernel runs on one thread (with it, the binary links the
    ``libgomp.so.1`` torch has already loaded). Elsewhere (Apple's clang has no OpenMP) the
    kernel is built without it and runs on one thread, as it did before."""
    if sys.platform.startswith("linux") and torch.backends.openmp.is_available():
        return ["-fopenmp"]
    return []


def _build_flags() -> list[str]:
    # IEEE arithmetic (no -ffast-math; the kernel's own exp vectorises without it), except that
    # floating-point exceptions may not trap, which lets gcc turn the exp's clamps into blends.
    capability = torch.backends.cpu.get_cpu_capability()
    return ["-O3", "-fno-trapping-math", *_openmp_flags(), *_ARCH_FLAGS.get(capability, [])]


def _build_key(flags: list[str]) -> str:
    """What the binary depends on: the sources, the flags, torch and Python."""
    digest = hashlib.sha256()
    for source in sorted(_SOURCES.iterdir()):
        if source.suffix in (".cpp", ".h"):
            digest.update(source.name.encode() + b"\0" + source.read_bytes())
    digest.update(repr((flags, torch.__version__, sys.version_info[:2], sys.platform)).encode())
    return digest.hexdigest()[:16]


def _import(path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(_MODULE, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@functools.cache
def _build() -> ModuleType | str:
    """The compiled kernel module, or the reason it could not be built.

    Built in a fresh temporary folder and moved into the cache with an atomic rename, so that
    concurrent processes (sweep workers) never see a half-written binary and a build killed
    midway leaves nothing that blocks the next one (torch's own cache waits forever on the lock
    file of a killed build).
    """
    try:
        flags = _build_flags()
        target = _cache_root() / _build_key(flags) / f"{_MODULE}.so"
        if target.exists():
            return _import(target)
        import ninja  # the build tool torch's extension loader runs; a pip dependency

        os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")
        from torch.utils.cpp_extension import load

        target.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=target.parent, prefix="build-") as folder:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                module = load(
                    name=_MODULE,
                    sources=[str(_SOURCES / name) for name in _SOURCE_FILES],
                    extra_include_paths=[str(_SOURCES)],
                    extra_cflags=flags,
                    extra_ldflags=_openmp_flags(),
                    build_directory=folder,
                    verbose=False,
                )
            built = Path(folder) / f"{_MODULE}.so"
            staged = target.with_name(f"{target.name}.{os.getpid()}.tmp")
            shutil.copyfile(built, staged)
            os.replace(staged, target)
        return module
    except Exception as error:  # any build failure means: use the fallback
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else ""
        return f"{type(error).__name__}: {first_line}"


def available() -> tuple[bool, str]:
    """Whether the fused kernel can run here (building it on first call), and if not, why."""
    built = _build()
    return (True, "") if isinstance(built, ModuleType) else (False, built)


def resolve(kernel: str, field: str = "model.gru_kernel") -> bool:
    """Whether ``field = kernel`` (``model.gru_kernel``, ``model.tx_kernel``) runs the fused
    kernel on this machine.

    ``auto`` uses it where it builds and warns once where it does not; ``fused`` raises then.
    """
    if kernel not in GRU_KERNELS:
        raise ValueError(f"{field}: {kernel!r} is not one of {', '.join(GRU_KERNELS)}")
    if kernel == "python":
        return False
    ok, why = available()
    if ok:
        return True
    if kernel == "fused":
        raise RuntimeError(f"{field}: fused: the kernel cannot be built here ({why})")
    _warn_fallback(field, why)
    return False


@functools.cache
def _warn_fallback(field: str, why: str) -> None:
    warnings.warn(
        f"{field} auto: the fused kernel cannot be built here ({why}); "
        "using the written-out torch ops (same equations, slower)",
        RuntimeWarning,
        stacklevel=3,
    )


def _kernel() -> Any:
    built = _build()
    if isinstance(built, str):
        raise RuntimeError(f"the fused GRU kernel is not available: {built}")
    return built


def _fold(tensor: Tensor, dim: int | None, size: int) -> Tensor:
    """``[..]`` with vmap dimension ``dim`` of ``size`` to ``[size * M, ..]`` (member-major)."""
    if dim is None:
        tensor = tensor.unsqueeze(0).expand(size, *tensor.shape)
    else:
        tensor = tensor.movedim(dim, 0)
    return tensor.reshape(size * tensor.shape[1], *tensor.shape[2:])


def _unfold(tensor: Tensor, size: int) -> Tensor:
    return tensor.reshape(size, tensor.shape[0] // size, *tensor.shape[1:])


def _wrapped(*tensors: Tensor | None) -> bool:
    """Whether any tensor is a torch.func wrapper (vmap / grad): then the kernel, which reads
    raw memory, must be reached through the Functions' transform rules."""
    return any(
        t is not None and torch._C._functorch.is_functorch_wrapped_tensor(t) for t in tensors
    )


def _kernel_backward(
    grad_states: Tensor | None, grad_last: Tensor | None, saved: tuple[Tensor, ...], need_dx: bool
) -> tuple[Tensor | None, ...]:
    """The gradients of ``(x, w_ih, w_hh, b_ih, b_hh)`` from those of the states and of the last
    state (``saved``: ``w_ih, w_hh``, the forward pass's states and saved gates, and ``x``); that
    of ``x`` only if ``need_dx`` (a window of data needs none; a second layer's input does)."""
    if grad_states is None and grad_last is None:
        return None, None, None, None, None
    if _wrapped(grad_states, grad_last, *saved):
        return _Backward.apply(grad_states, grad_last, *saved, need_dx)
    # Without need_dx the kernel returns an undefined dx, which reaches Python as None.
    return tuple(_kernel().backward(grad_states, grad_last, *saved, need_dx))


class _Backward(torch.autograd.Function):
    """The layer's backward pass as one node, for torch.func transforms (a vmap rule; no
    double backward). Without wrapped tensors :func:`_kernel_backward` calls the kernel itself."""

    @staticmethod
    def forward(  # type: ignore[override]
        grad_states: Tensor | None,
        grad_last: Tensor | None,
        w_ih: Tensor,
        w_hh: Tensor,
        states: Tensor,
        saved: Tensor,
        x: Tensor,
        need_dx: bool,
    ) -> tuple[Tensor | None, ...]:
        return tuple(
            _kernel().backward(grad_states, grad_last, w_ih, w_hh, states, saved, x, need_dx)
        )

    @staticmethod
    def setup_context(ctx: Any, inputs: Any, output: Any) -> None:
        pass

    @staticmethod
    def backward(ctx: Any, *grads: Tensor) -> Any:
        raise RuntimeError("the fused GRU kernel has no second derivative")

    @staticmethod
    def vmap(info: Any, in_dims: Any, *args: Any) -> Any:
        folded = [
            a if not isinstance(a, Tensor) else _fold(a, d, info.batch_size)
            for a, d in zip(args, in_dims, strict=True)
        ]
        outs = _Backward.apply(*folded)
        return (
            tuple(None if o is None else _unfold(o, info.batch_size) for o in outs),
            tuple(None if o is None else 0 for o in outs),
        )


class _TransformableForward(torch.autograd.Function):
    """The layer for torch.func transforms (vmap / grad: populations, per-sample gradients):
    ``setup_context`` style, and a ``vmap`` rule that folds the vmapped dimension into the
    kernel's ``M``. Plain autograd (a single run) takes the kernel's own C++ autograd node
    (``forward_autograd``), which costs 20-40 us less per call than a Python Function."""

    @staticmethod
    def forward(  # type: ignore[override]
        x: Tensor, w_ih: Tensor, w_hh: Tensor, b_ih: Tensor, b_hh: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        states, saved, last = _kernel().forward(x, w_ih, w_hh, b_ih, b_hh, True, True)
        return states, saved, last

    @staticmethod
    def setup_context(ctx: Any, inputs: Any, output: Any) -> None:
        x, w_ih, w_hh, _, _ = inputs
        states, saved, _ = output
        ctx.mark_non_differentiable(saved)
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(w_ih, w_hh, states, saved, x)

    @staticmethod
    def backward(
        ctx: Any, grad_states: Tensor | None, _saved: Any, grad_last: Tensor | None
    ) -> Any:
        return _kernel_backward(grad_states, grad_last, ctx.saved_tensors, ctx.needs_input_grad[0])

    @staticmethod
    def vmap(info: Any, in_dims: Any, *args: Tensor) -> Any:
        folded = [_fold(a, d, info.batch_size) for a, d in zip(args, in_dims, strict=True)]
        outs = _TransformableForward.apply(*folded)
        return tuple(_unfold(o, info.batch_size) for o in outs), (0, 0, 0)


# For torch.compile (sac.compile): dynamo cannot trace the C++ call inside the Functions above,
# and a graph break at every layer made the compiled 3RL loss slower than the eager one. As
# torch.library custom ops the kernel is one opaque node of the compiled graph (forward and,
# through register_autograd, backward); their fake implementations give the output shapes.
# The names carry a version: torch's on-disk compile caches (Inductor's, AOTAutograd's) know a
# custom op by its name only, so a graph cached before a change of an op's arguments or output
# layout would call the new op as the old one; a new version makes new names.
@torch.library.custom_op("tacrl::fused_gru_forward_v4", mutates_args=())
def _forward_op(
    x: Tensor, w_ih: Tensor, w_hh: Tensor, b_ih: Tensor, b_hh: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    states, saved, last = _kernel().forward(x, w_ih, w_hh, b_ih, b_hh, True, True)
    return states, saved, last


@_forward_op.register_fake
def _forward_shapes(
    x: Tensor, w_ih: Tensor, w_hh: Tensor, b_ih: Tensor, b_hh: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    M, B, T, _ = x.shape
    H = w_hh.shape[2]
    return x.new_empty(M, H, T, B), x.new_empty(M, T, 4 * H, B), x.new_empty(M, B, H)


@torch.library.custom_op("tacrl::fused_gru_backward_v4", mutates_args=())
def _backward_op(
    grad_states: Tensor | None,
    grad_last: Tensor | None,
    w_ih: Tensor,
    w_hh: Tensor,
    states: Tensor,
    saved: Tensor,
    x: Tensor,
    need_dx: bool,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The kernel's backward pass; without ``need_dx``, an empty tensor in place of ``dx`` (a
    custom op's outputs are tensors)."""
    dx, dw_ih, dw_hh, db_ih, db_hh = _kernel().backward(
        grad_states, grad_last, w_ih, w_hh, states, saved, x, need_dx
    )
    return dx if need_dx else x.new_empty(0), dw_ih, dw_hh, db_ih, db_hh


@_backward_op.register_fake
def _backward_shapes(
    grad_states: Tensor | None,
    grad_last: Tensor | None,
    w_ih: Tensor,
    w_hh: Tensor,
    states: Tensor,
    saved: Tensor,
    x: Tensor,
    need_dx: bool,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    M, B, T, D = x.shape
    return (  # dx: the kernel's [M, D, T, B] buffer, permuted
        x.new_empty(M, D, T, B).permute(0, 3, 2, 1) if need_dx else x.new_empty(0),
        torch.empty_like(w_ih),
        torch.empty_like(w_hh),
        w_ih.new_empty(M, w_ih.shape[1]),
        w_ih.new_empty(M, w_ih.shape[1]),
    )


def _op_setup_context(ctx: Any, inputs: Any, output: Any) -> None:
    x, w_ih, w_hh, _, _ = inputs
    states, saved, _ = output
    ctx.save_for_backward(w_ih, w_hh, states, saved, x)


def _op_backward(
    ctx: Any, grad_states: Tensor | None, _saved: Any, grad_last: Tensor | None
) -> tuple[Tensor | None, ...]:
    need_dx = ctx.needs_input_grad[0]
    dx, *weights = _backward_op(grad_states, grad_last, *ctx.saved_tensors, need_dx)
    return (dx if need_dx else None, *weights)


_forward_op.register_autograd(_op_backward, setup_context=_op_setup_context)


def _members_layer(*members: Tensor) -> tuple[Tensor, Tensor]:
    """The layer's states and last state for ``[M, ...]`` operands, recorded for autograd."""
    states, _, last = _kernel().forward_autograd(*members)
    return states, last


def gru_layer(
    x: Tensor, w_ih: Tensor, w_hh: Tensor, b_ih: Tensor, b_hh: Tensor, keep_sequence: bool
) -> Tensor:
    """One GRU layer over ``x: [B, h, D]`` from a zero state with ``nn.GRU``'s parameters:
    the last hidden state ``[B, H]``, or every state ``[B, h, H]`` when ``keep_sequence``.
    Same contract as the written-out ``encoders._gru_layer``."""
    args = (x, w_ih, w_hh, b_ih, b_hh)
    compiling = torch.compiler.is_compiling()
    wrapped = not compiling and _wrapped(*args)
    if wrapped and in_members_vmap():
        # A population's loss, autograd outside its vmap: the members are the kernel's M weight
        # sets, through its C++ autograd node (the Functions' vmap rules, reached through
        # torch.func's Python machinery, made a one-member 3RL update 1.65x slower).
        states, last = over_members(_members_layer, *args)
    elif compiling or wrapped:
        # With the weight sets' dimension M made explicit, which the vmap rules fold into.
        members = tuple(a[None] for a in args)
        if compiling:  # sac.compile: the kernel as one node of the graph
            states, _, last = _forward_op(*members)
        else:  # other torch.func transforms (per-sample gradients: vmap(grad(...)))
            states, _, last = _TransformableForward.apply(*members)
        states, last = states[0], last[0]
    # One weight set: the kernel reads the tensors without M (no views, no autograd nodes).
    elif torch.is_grad_enabled() and any(a.requires_grad for a in args):
        states, _, last = _kernel().forward_autograd(*args)
    else:  # acting and targets: no autograd node, nothing kept for a backward pass
        states, _, last = _kernel().forward(*args, False, keep_sequence)
    return states.permute(2, 1, 0) if keep_sequence else last
