"""Networks as functions of the parameters they are called with, and the members' ``vmap``.

A population runs one copy of the networks (its template) on the rows of its parameter table,
every member at once, under ``torch.func.vmap``. Its eager loss pays Python for each call:
``torch.func.functional_call`` swaps every parameter in and out through a generic accessor, and
``vmap`` flattens and rebuilds its arguments and outputs through pytrees, checking each leaf.
In a cProfile of a one-member MLP population (which inflates many small Python calls) the two
took about a fifth of its time. :class:`Rebinding` and :func:`members_vmap` do the same for
the structures the population passes (dicts, tuples and tensors), with the slots and checks
worked out once: the population's acting got 0.3-0.4 ms faster per lockstep step at K = 1 to
8, and its update a little (``benchmarks/README.md``, fourteenth session). Under
``torch.compile`` both hand over to torch.func's own, which Dynamo traces.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import torch
from torch import Tensor, nn
from torch._C._functorch import (
    _add_batch_dim,
    _remove_batch_dim,
    _vmap_decrement_nesting,
    _vmap_increment_nesting,
)
from torch._functorch.predispatch import lazy_load_decompositions
from torch.func import functional_call, vmap

__all__ = ["Rebinding", "members_vmap"]


class Rebinding:
    """``module`` called with other tensors in place of its parameters and buffers, by name
    (``torch.func.functional_call`` with ``tie_weights=False``): :meth:`call` puts them in the
    module's slots, runs its forward and puts the module's own back, also on error.

    The slots (owning submodule, attribute) of every name are looked up once, here; a name the
    module does not have is refused at the call (``KeyError`` naming it)."""

    def __init__(self, module: nn.Module) -> None:
        self.module = module
        self._slots: dict[str, tuple[dict[str, Any], str]] = {}
        for prefix, sub in module.named_modules(remove_duplicate=False):
            for store in (sub._parameters, sub._buffers):
                for attr in store:
                    self._slots[f"{prefix}.{attr}" if prefix else attr] = (store, attr)

    def call(
        self, tensors: Mapping[str, Tensor] | tuple[Mapping[str, Tensor], ...], *args: Any
    ) -> Any:
        """``module(*args)`` with ``tensors`` (a dict, or a tuple of dicts with distinct names)
        in the slots of their names."""
        if torch.compiler.is_compiling():
            return functional_call(self.module, tensors, args, tie_weights=False)
        with self._bound(tensors if isinstance(tensors, tuple) else (tensors,)):
            return self.module(*args)

    @contextmanager
    def _bound(self, tensors: tuple[Mapping[str, Tensor], ...]) -> Iterator[None]:
        own: list[tuple[dict[str, Any], str, Any]] = []
        try:
            for named in tensors:
                for name, tensor in named.items():
                    store, attr = self._slots[name]
                    own.append((store, attr, store[attr]))
                    store[attr] = tensor
            yield
        finally:
            for store, attr, value in reversed(own):
                store[attr] = value


def members_vmap(
    fn: Callable[..., Any], in_dims: tuple[Any, ...], randomness: str = "error"
) -> Callable[..., Any]:
    """``torch.func.vmap(fn, in_dims, out_dims=0, randomness)`` for arguments made of dicts,
    tuples, lists, tensors and ``None`` (``in_dims``: one entry per argument, an int or
    ``None`` for the whole of it, or a tuple matching a tuple argument), returning a tensor or
    a dict or tuple of them: the same calls into torch.func as its ``vmap`` (the nesting level,
    the batched inputs, the outputs unwrapped at dimension 0), without its pytree pass and
    per-leaf checks. Under ``torch.compile``: torch.func's.
    """

    def run(*args: Any) -> Any:
        if torch.compiler.is_compiling():
            return vmap(fn, in_dims=in_dims, randomness=randomness)(*args)
        size = _batch_size(args, in_dims)
        if size is None:
            raise ValueError("members_vmap: no argument is batched")
        lazy_load_decompositions()  # once per process (vmap's batching decompositions)
        level = _vmap_increment_nesting(size, randomness)
        try:
            return _unbatched(fn(*_batched(args, in_dims, level)), level, size)
        finally:
            _vmap_decrement_nesting()

    return run


def _batch_size(value: Any, dim: Any) -> int | None:
    if dim is None or value is None:
        return None
    if isinstance(value, Tensor):
        return value.shape[dim]
    if isinstance(value, Mapping):
        value = list(value.values())
    for i, item in enumerate(value):
        size = _batch_size(item, dim[i] if isinstance(dim, tuple) else dim)
        if size is not None:
            return size
    return None


def _batched(value: Any, dim: Any, level: int) -> Any:
    if dim is None or value is None:
        return value
    if isinstance(value, Tensor):
        return _add_batch_dim(value, dim, level)
    if isinstance(value, Mapping):
        return {name: _batched(item, dim, level) for name, item in value.items()}
    dims = dim if isinstance(dim, tuple) else (dim,) * len(value)
    return type(value)(_batched(item, d, level) for item, d in zip(value, dims, strict=True))


def _unbatched(value: Any, level: int, size: int) -> Any:
    if isinstance(value, Tensor):
        return _remove_batch_dim(value, level, size, 0)
    if isinstance(value, Mapping):
        return {name: _unbatched(item, level, size) for name, item in value.items()}
    return type(value)(_unbatched(item, level, size) for item in value)
