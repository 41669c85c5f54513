"""Context encoders: what a network sees besides the current observation (and action).

Each encoder maps its inputs to a context vector ``z: [B, output_dim]`` that is concatenated to
the actor input ``(s, z)`` and the critic input ``(s, a, z)``. Actor and critic own separate
encoders (the critic's is shared by its twin Q networks).

- :class:`NoContext`: the plain MLP; nothing besides ``s``.
- :class:`TaskIdEncoder`: the one-hot task ID (task-aware), which the trunks read as a lookup.
- :class:`GRUEncoder`: a GRU over the history window (task-agnostic; 3RL's encoder).
- :class:`TransformerEncoder`: a transformer encoder over the same window (the TX baseline).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from tacrl.models import fused_gru
from tacrl.models.dropout import DropoutSeeds, dropout, next_seed
from tacrl.models.fused_attention import newest_attention
from tacrl.models.layers import fused_linear, kernel_applies, linear


class ContextEncoder(nn.Module):
    """Base class. Subclasses set the three class attributes and implement ``forward``."""

    output_dim: int = 0
    needs_task_id: bool = False
    needs_history: bool = False

    @property
    def stochastic(self) -> bool:
        """Whether a training forward pass draws random numbers (dropout): then two passes
        over the same input differ, and one context cannot stand in for another."""
        return False

    def forward(self, task: Tensor | None, history: Tensor | None) -> Tensor | None:
        """``task: [B]`` (long) and ``history: [B, h, D]`` to ``z: [B, output_dim]`` (or None)."""
        raise NotImplementedError


class NoContext(ContextEncoder):
    """No context: the network sees the observation only."""

    def forward(self, task: Tensor | None, history: Tensor | None) -> Tensor | None:
        return None


# Up to this many tasks the trunks multiply the one-hot task ID as inputs; beyond it they add
# the task's weight column instead (layers.task_rows). Its gather, scatter and slices cost more
# than a few input columns: a population of 16 ran 1.1-1.2x slower that way at 8 and 16 tasks,
# alike at 32, faster at 64 (1.2-1.5x) and 256 (1.6x; benchmarks/README.md, twentieth session).
ONE_HOT_MAX_TASKS = 32


class TaskIdEncoder(ContextEncoder):
    """The task ID as a one-hot over ``num_tasks`` slots (the TaskID baseline).

    The one-hot is the last ``num_tasks`` inputs of the actor's and the critic's trunks
    (``output_dim``). Up to :data:`ONE_HOT_MAX_TASKS` tasks ``forward`` returns it; beyond,
    ``as_rows`` is set, no vector is built (``forward`` returns None) and the trunks' first
    layer adds the task's weight column, the one-hot's product (``task_inputs`` of
    :class:`tacrl.models.layers.MLP` and :class:`~tacrl.models.layers.EnsembleMLP`). A
    property of the number of tasks, so a single run and its population members (of the same
    number of tasks) compute alike.
    """

    needs_task_id = True

    def __init__(self, num_tasks: int) -> None:
        super().__init__()
        self.num_tasks = num_tasks
        self.output_dim = num_tasks
        self.as_rows = num_tasks > ONE_HOT_MAX_TASKS

    def forward(self, task: Tensor | None, history: Tensor | None) -> Tensor | None:
        if task is None:
            raise ValueError("TaskIdEncoder needs the task ID")
        if self.as_rows:
            return None
        # A comparison, not F.one_hot: that checks its input's range with .item(), which vmap
        # (populations) cannot batch; the values are the same.
        slots = torch.arange(self.num_tasks, device=task.device)
        return (task.unsqueeze(-1) == slots).float()


class GRUEncoder(ContextEncoder):
    """A 1-layer GRU over the window ``[B, h, D]``; the last hidden state is the context.

    As in the reference code, the GRU starts from a zero hidden state at every forward pass (no
    stored hidden states, no burn-in), so the context is a function of the window alone and
    acting and training compute it identically. Padded positions before an episode start are zero
    tuples; for t < h the context therefore also tells how far into the episode the agent is.

    ``kernel`` (``model.gru_kernel``): ``fused`` runs each layer through the C++ kernel of
    :mod:`tacrl.models.fused_gru`, ``python`` through :func:`_gru_layer`; ``auto`` takes the
    kernel where it builds. Both compute ``nn.GRU``'s equations with its parameters (the
    ``gru`` module holds them) and agree to rounding; ``kernel_used`` says which runs on the
    CPU. The kernel is a CPU kernel: float32 windows on another device (``--device cuda``)
    take the written-out recurrence, whose ops run there.
    """

    needs_history = True

    def __init__(
        self, tuple_dim: int, context_size: int = 30, num_layers: int = 1, kernel: str = "auto"
    ) -> None:
        super().__init__()
        self.output_dim = context_size
        self.gru = nn.GRU(tuple_dim, context_size, num_layers=num_layers, batch_first=True)
        self.kernel_used = "fused" if fused_gru.resolve(kernel) else "python"
        # Each layer's parameter names, looked up at every call (so that functional_call's
        # substituted tensors are the ones used), without formatting them each time.
        self._layer_names = tuple(
            tuple(f"{kind}_l{layer}" for kind in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"))
            for layer in range(num_layers)
        )

    def forward(self, task: Tensor | None, history: Tensor | None) -> Tensor:
        if history is None:
            raise ValueError("GRUEncoder needs the history window")
        fused = self.kernel_used == "fused" and history.is_cpu and history.dtype == torch.float32
        run_layer = fused_gru.gru_layer if fused else _gru_layer
        # The GRU's parameter dict itself, where functional_call and torch.func put the tensors
        # they substitute (a dict lookup is 0.1 us; getattr through nn.Module's is 1 us).
        params, last = self.gru._parameters, len(self._layer_names) - 1
        x = history
        for layer, (w_ih, w_hh, b_ih, b_hh) in enumerate(self._layer_names):
            x = run_layer(
                x,
                params[w_ih],
                params[w_hh],
                params[b_ih],
                params[b_hh],
                keep_sequence=layer < last,
            )
        return x


def _gru_layer(
    x: Tensor, w_ih: Tensor, w_hh: Tensor, b_ih: Tensor, b_hh: Tensor, keep_sequence: bool
) -> Tensor:
    """One GRU layer over ``x: [B, h, D]`` from a zero state, with ``nn.GRU``'s equations
    and parameters (gates ordered r, z, n): the last hidden state ``[B, H]``, or every hidden
    state ``[B, h, H]`` when ``keep_sequence``.

    Written out rather than calling ``nn.GRU`` so that the same code runs for one agent and,
    under ``torch.func.vmap``, for a population of agents with identical numbers (``nn.GRU``'s
    fused kernel has no batching rule and falls back to a different decomposition).

    On a CPU a window of 8 steps is a chain of small ops whose cost is mostly per-op overhead,
    forward and in autograd's backward, so the recurrence uses as few ops as the equations
    allow: the input projections of all ``h`` steps are one matmul with the hidden biases of
    the r and z gates folded in (``b_hn`` stays inside ``r * (W_hn h + b_hn)``), each gate
    group's hidden matmul adds its input term in the same ``addmm``, the candidate is one
    ``addcmul``, the update ``(1 - z) * n + z * h`` one ``lerp``, and the first step (zero
    state) needs no hidden matmul. Agrees with ``nn.GRU`` to rounding (tested to 1e-5; about
    1e-7 relative, from the order of the bias additions).
    """
    hidden = w_hh.shape[1]
    sizes = [2 * hidden, hidden]
    w_rz, w_n = w_hh.split(sizes)
    bias_rz, bias_n = b_hh.split(sizes)
    # unbind / split rather than indexing: their backward passes are one stack / cat, where
    # each index's backward would fill and add a zero tensor of the whole input's size.
    gates_x = F.linear(x, w_ih, b_ih + F.pad(bias_rz, (0, hidden)))  # [B, h, 3H]
    gx_rz, gx_n = gates_x.split(sizes, dim=-1)
    w_rz_t, w_n_t = w_rz.t(), w_n.t()
    states = []
    h: Tensor | None = None
    for a_rz, a_n in zip(gx_rz.unbind(1), gx_n.unbind(1), strict=True):
        if h is None:
            r, z = torch.sigmoid(a_rz).chunk(2, dim=-1)
            n = torch.tanh(torch.addcmul(a_n, r, bias_n))
            h = n - z * n  # (1 - z) * n + z * 0
        else:
            r, z = torch.sigmoid(torch.addmm(a_rz, h, w_rz_t)).chunk(2, dim=-1)
            n = torch.tanh(torch.addcmul(a_n, r, torch.addmm(bias_n, h, w_n_t)))
            h = torch.lerp(n, h, z)  # n + z * (h - n)
        states.append(h)
    assert h is not None, "an empty history window"
    return torch.stack(states, dim=1) if keep_sequence else h


POSITIONAL = ("learned", "sinusoidal")
TOKEN_EMBEDDINGS = ("learned", "none")


def sinusoidal_positions(length: int, dim: int) -> Tensor:
    """Fixed sinusoidal embeddings (Vaswani et al., 2017): ``[length, dim]``, any ``dim``.

    Row ``p`` is ``sin(p * w_i)`` in even columns and ``cos(p * w_i)`` in odd columns, with
    ``w_i = 10000^(-2i / dim)``; an odd ``dim`` simply has one more sine than cosine column.
    """
    position = torch.arange(length, dtype=torch.float32).unsqueeze(1)
    frequency = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(1e4) / dim))
    angles = position * frequency  # [length, ceil(dim / 2)]
    table = torch.zeros(length, dim)
    table[:, 0::2] = torch.sin(angles)
    table[:, 1::2] = torch.cos(angles[:, : dim // 2])
    return table


class TransformerEncoder(ContextEncoder):
    """A transformer encoder over the window ``[B, L, D]``; the last token gives the context.

    Same input as :class:`GRUEncoder` (left zero-padded windows, newest tuple last, see
    :mod:`tacrl.models.history`), same output width ``context_size``, so actor and critic
    inputs have the same shape as with the RNN.

    - Tokens: ``token_embedding="learned"`` maps each tuple with ``Linear(D, hidden_size)``,
      scaled by ``sqrt(d_model)`` as in Vaswani et al. (and the reference code), so
      ``d_model = hidden_size``. With ``"none"`` the raw tuple is the token (the reference code's
      choice: ``d_model = D``), zero-padded to the next multiple of ``num_heads`` because
      attention splits ``d_model`` evenly over heads; the extra columns carry only the positional
      embedding. In both cases ``hidden_size`` is also the feed-forward width (as the reference).
    - Positions are counted *backwards from the current step* (age 0 = newest tuple): a window's
      valid suffix keeps its positional embeddings however much padding precedes it, and a
      window shorter than ``history_length`` (``L < h``) is accepted. ``"learned"``: a
      parameter ``[h, d_model]`` (initialised N(0, 1) like the reference's ``nn.Embedding``);
      ``"sinusoidal"``: the fixed table of :func:`sinusoidal_positions`.
    - Padding: the zero tuples before the episode start are masked out as attention keys (in
      every layer), so the context depends on the episode's own steps only: the output for a
      window equals the output for the same window with more (or less) leading padding. A
      position counts as padding when it and every position before it are all-zero tuples
      (padding is a prefix by construction; a real tuple is never all-zero in practice as it
      holds the observation). The newest position is never masked, so every row attends to
      at least one key.
    - Dropout (``dropout``, on the embedded tokens and inside the layers, as the reference) is
      applied only when the module is in training mode *and* gradients are enabled, i.e. only
      in the loss computations of an update. Acting (``SAC.act`` runs under ``no_grad``),
      evaluation and the SAC target computation are deterministic without any caller having
      to switch modes; ``eval()`` also turns it off. The reference code forgot to turn it off
      at evaluation. The masks come from :func:`tacrl.models.dropout.dropout` (a hashed
      counter, six times faster on CPU than ``F.dropout``'s Bernoulli draws, the same
      distribution), seeded in an SAC update from the agent's own generator
      (``dropout_seeds``), so a population's member draws its single run's masks.
    - Layers: ``nn.TransformerEncoderLayer`` (post-norm, GELU, ``batch_first``), as the
      reference, holding the parameters (names and initialisation unchanged). The forward
      pass is written out here (:meth:`_layer`): attention as products, sums and a softmax, so
      that ``vmap`` batches it for populations (torch 2.13 has no batching rule for the CPU
      flash attention ``nn.MultiheadAttention`` calls, and would loop over members), and the
      last layer computes only the newest token, the only one the context reads. The
      numbers equal ``nn.TransformerEncoder``'s to float rounding (tested).
      The context is ``Linear(d_model, context_size)`` of the newest token.
    - ``kernel`` (``model.tx_kernel``): with one layer (the paper's), ``fused`` computes the
      front of the layer, from the window to the newest token's attention output, with the C++
      kernel of :mod:`tacrl.models.fused_attention` (the same masks, the same numbers to
      rounding), and the linear layers after it (the output projection, the feed-forward
      block, the context) with the trunk kernel's (:func:`~tacrl.models.layers.fused_linear`:
      a population acts 1.6-2x faster than through per-member matmuls); ``python`` with the
      torch ops of :meth:`_layer`; ``auto`` takes the kernel where
      it builds. ``kernel_used`` says which runs on the CPU; more layers, other devices,
      ``torch.compile`` and torch.func transforms other than a population's vmap (per-sample
      gradients) take the torch ops.
    """

    needs_history = True

    def __init__(
        self,
        tuple_dim: int,
        context_size: int = 30,
        hidden_size: int = 16,
        num_heads: int = 1,
        num_layers: int = 1,
        positional: str = "learned",
        token_embedding: str = "learned",
        history_length: int = 8,
        dropout: float = 0.1,
        kernel: str = "auto",
    ) -> None:
        super().__init__()
        if positional not in POSITIONAL:
            raise ValueError(f"model.tx_positional: {positional!r} is not one of {POSITIONAL}")
        if token_embedding not in TOKEN_EMBEDDINGS:
            raise ValueError(
                f"model.tx_token_embedding: {token_embedding!r} is not one of {TOKEN_EMBEDDINGS}"
            )
        if num_heads < 1 or hidden_size < 1 or num_layers < 1 or history_length < 1:
            raise ValueError("model: tx heads, hidden size, layers and history length must be >= 1")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"model.tx_dropout: {dropout} is not in [0, 1)")
        if token_embedding == "learned" and hidden_size % num_heads:
            raise ValueError(
                f"model.tx_hidden_size: {hidden_size} is not divisible by tx_heads={num_heads}"
            )
        self.output_dim = context_size
        self.tuple_dim = tuple_dim
        self.history_length = history_length
        self.dropout = dropout
        if token_embedding == "learned":
            self.d_model = hidden_size
            self.token: nn.Linear | None = nn.Linear(tuple_dim, hidden_size)
        else:
            self.d_model = -(-tuple_dim // num_heads) * num_heads  # ceil to a multiple of heads
            self.token = None
        if positional == "learned":
            self.position = nn.Parameter(torch.randn(history_length, self.d_model))
        else:
            self.register_buffer(
                "position", sinusoidal_positions(history_length, self.d_model), persistent=False
            )
        layer = nn.TransformerEncoderLayer(
            self.d_model,
            num_heads,
            dim_feedforward=hidden_size,
            dropout=dropout,
            activation="gelu",
            batch_first=True,
        )
        # Holds the layers' parameters (their names are the checkpoints' and the layout's);
        # its forward pass is not called: see _layer. (No nested tensors: nothing to build.)
        self.layers = nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False)
        self.output = nn.Linear(self.d_model, context_size)
        fused = fused_gru.resolve(kernel, "model.tx_kernel") and num_layers == 1
        self.kernel_used = "fused" if fused else "python"
        self.member_batched = False  # see layers.batch_members_exactly
        # Set by SACNetworks.forward for one loss: its dropout calls' seeds, from the agent's
        # own generator; None: each call draws its seed from the global generator.
        self.dropout_seeds: DropoutSeeds | None = None

    @property
    def stochastic(self) -> bool:
        return self.dropout > 0.0

    def forward(self, task: Tensor | None, history: Tensor | None) -> Tensor:
        """``history: [B, L, D]`` (``L <= history_length``) to ``z: [B, context_size]``."""
        if history is None:
            raise ValueError("TransformerEncoder needs the history window")
        length = history.shape[1]
        if length > self.history_length:
            raise ValueError(
                f"history window of {length} steps is longer than history_length="
                f"{self.history_length}"
            )
        stochastic = self.training and torch.is_grad_enabled()
        # Slot j of the window is (L - 1 - j) steps old: positions counted from the newest.
        positions = self.position[:length].flip(0)
        layers = self.layers.layers
        if (
            self.kernel_used == "fused"
            and not history.requires_grad  # the kernel gives the window no gradient
            and kernel_applies(history)
        ):
            layer = layers[0]
            attention = layer.self_attn
            drop = self.dropout if stochastic else 0.0
            # The seeds of the tokens' and the attention weights' dropout, in the torch ops' order.
            seeds = None
            if drop > 0.0:
                seeds = torch.stack(
                    [next_seed(self.dropout_seeds, history), next_seed(self.dropout_seeds, history)]
                )
            token, mixed = newest_attention(
                history,
                None if self.token is None else self.token.weight,
                None if self.token is None else self.token.bias,
                positions,
                attention.in_proj_weight,
                attention.in_proj_bias,
                seeds,
                drop,
                math.sqrt(self.d_model),
                attention.num_heads,
            )
            rows = self._after_attention(layer, token, mixed, stochastic, fused=True)
            return fused_linear(rows, self.output)

        # Padding = the all-zero prefix of the window; the newest step always counts as valid.
        # Whether a tuple has a nonzero (or NaN) element: the sum of its magnitudes is not 0
        # (history.ne(0).any(-1) reduces the narrow rows of bools 2-7x slower on CPU, and a
        # population's loss runs it on every window of every member, five times an update).
        nonzero = history.abs().sum(dim=-1) != 0  # [B, L]
        valid = nonzero.cumsum(dim=1) > 0
        valid[:, -1] = True

        if self.token is not None:
            tokens = self._linear(history, self.token) * math.sqrt(self.d_model)
        else:
            tokens = F.pad(history, (0, self.d_model - self.tuple_dim))
        tokens = self._dropout(tokens + positions, stochastic)
        padding = ~valid
        for i, layer in enumerate(layers):
            tokens = self._layer(
                layer, tokens, padding, stochastic, newest_only=i == len(layers) - 1
            )
        return self._linear(tokens[:, -1], self.output)

    def _linear(self, x: Tensor, layer: nn.Linear) -> Tensor:
        return linear(x, layer.weight, layer.bias, self.member_batched)

    def _dropout(self, x: Tensor, stochastic: bool) -> Tensor:
        return dropout(x, self.dropout, stochastic, self.dropout_seeds)

    def _layer(
        self,
        layer: nn.TransformerEncoderLayer,
        x: Tensor,
        padding: Tensor,
        stochastic: bool,
        newest_only: bool,
    ) -> Tensor:
        """``nn.TransformerEncoderLayer``'s post-norm forward pass on ``x: [B, L, d_model]``
        with key padding ``padding: [B, L]`` (True: ignored), dropout where it applies it
        (attention weights, both residual branches, inside the feed-forward block);
        ``newest_only``: for the newest token alone (``[B, 1, d_model]``)."""
        attention = layer.self_attn
        heads, width = attention.num_heads, self.d_model
        head_width = width // heads
        batch, length = x.shape[0], x.shape[1]
        weight, bias = attention.in_proj_weight, attention.in_proj_bias
        key_value = linear(x, weight[width:], bias[width:], self.member_batched)  # [B, L, 2W]
        if newest_only:
            # A copy: on a strided [B, 1, W] view F.linear multiplies and then adds the bias,
            # on a contiguous one it adds the bias inside the matmul (addmm), which is what a
            # population's batched linear layer (layers._BatchedLinear) does for every input.
            x = x[:, -1:].contiguous()
        query = linear(x, weight[:width], bias[:width], self.member_batched)
        queries = x.shape[1]

        def split_heads(t: Tensor, n: int) -> Tensor:  # [B, n, d_model] -> [B, H, n, d_head]
            return t.reshape(batch, n, heads, head_width).transpose(1, 2)

        key, value = key_value.chunk(2, dim=-1)
        # Attention over a window of a few steps as products and sums, not matmuls: batched
        # matmuls of [n, d_head] x [d_head, L] matrices cost more per sample than their
        # arithmetic (a population's vmap multiplies members x batch x heads of them).
        # [B, H, n, 1, d_head] * [B, H, 1, L, d_head], summed over d_head: [B, H, n, L].
        scores = split_heads(query, queries).unsqueeze(-2) * split_heads(key, length).unsqueeze(-3)
        scores = scores.sum(-1)
        scores = (scores / math.sqrt(head_width)).masked_fill(padding[:, None, None, :], -math.inf)
        weights = self._dropout(scores.softmax(dim=-1), stochastic)
        # [B, H, n, L, 1] * [B, H, 1, L, d_head], summed over L: [B, H, n, d_head].
        mixed = (weights.unsqueeze(-1) * split_heads(value, length).unsqueeze(-3)).sum(-2)
        mixed = mixed.transpose(1, 2).reshape(batch, queries, width)
        return self._after_attention(layer, x, mixed, stochastic, fused=False)

    def _after_attention(
        self,
        layer: nn.TransformerEncoderLayer,
        x: Tensor,
        mixed: Tensor,
        stochastic: bool,
        fused: bool,
    ) -> Tensor:
        """The rest of the layer from its tokens ``x`` and their attention output ``mixed``
        (heads side by side, ``[..., d_model]`` each): the output projection, the residual
        branches with their dropout, the norms and the feed-forward block. ``fused``: after
        the fused front, on rows ``[B, d_model]``, whose linear layers are the trunk kernel's
        (:func:`~tacrl.models.layers.fused_linear`)."""

        def project(t: Tensor, linear_layer: nn.Linear) -> Tensor:
            return fused_linear(t, linear_layer) if fused else self._linear(t, linear_layer)

        mixed = project(mixed, layer.self_attn.out_proj)
        x = _layer_norm(x + self._dropout(mixed, stochastic), layer.norm1)
        hidden = project(x, layer.linear1)
        hidden = self._dropout(F.gelu(hidden), stochastic)
        out = project(hidden, layer.linear2)
        return _layer_norm(x + self._dropout(out, stochastic), layer.norm2)


def _layer_norm(x: Tensor, norm: nn.LayerNorm) -> Tensor:
    """``norm(x)`` written out: the fused kernel's backward pass sums its weight and bias
    gradients in another order than ``vmap``'s batching rule of it does, so a population's
    members would differ from their single runs in the last bits; these ops sum alike."""
    mean = x.mean(dim=-1, keepdim=True)
    centred = x - mean
    variance = centred.pow(2).mean(dim=-1, keepdim=True)
    return centred * torch.rsqrt(variance + norm.eps) * norm.weight + norm.bias


def concat_context(x: Tensor, z: Tensor | None) -> Tensor:
    """``cat([x, z], -1)``, or ``x`` when there is no context."""
    return x if z is None else torch.cat([x, z], dim=-1)
