"""The population-invariant networks of :class:`~sb3_mattar.mattar.policies.PINPolicy` (docs/design.md).

Two networks (the policy keeps a target copy of each):

- :class:`AgentNetwork`, shared by all agents. Own token -> query, other entity tokens -> keys and
  values, ``h = softmax(q K^T / sqrt(d_k)) V``; ``[own embedding, h, z]`` into a GRU; basic-action Q
  values from ``[GRU output, z]``; the Q value of "act on target j" from
  ``[target token embedding, GRU output, z]``, so the number of actions follows the number of targets.
- :class:`AttentionMixer`, monotonic (QMIX). Self-attention over the state's entity tokens pooled to
  ``h_state``; hypernetworks from ``[h_state, z, agent i's state token]`` give agent i's non-negative
  first-layer weights; ``[h_state, z]`` give the bias, the final weights and V(s). A layout without
  per-agent state tokens falls back to the standard QMIX hypernetworks of the flat state.

Every module reads tokens by entity *type*, so one set of weights serves every team size of a
family. The networks work on whole sequences ``[B, T, n_agents, ...]`` at once: the GRU input does
not depend on earlier outputs, so attention and heads are batched over all timesteps and the GRU
runs as one ``nn.GRU`` call. Acting uses the same modules with ``T = 1``.
"""

from __future__ import annotations

import math

import torch as th
from torch import nn

from sb3_mattar.common.layout import EntityGroup, EntityLayout

# the logit of a masked entry (an absent entity, an unavailable action): a large negative number, not -inf,
# so softmax and argmax stay free of NaN when nothing is available
MASKED_LOGIT = -1e9


def module_key(name: str) -> str:
    """An entity group or token type name as an ``nn.ModuleDict`` key (which may hold no ``.``)."""
    return name.replace(".", "_").replace(":", "__")


# where the agent network reads z (AgentNetwork's z_input)
Z_INPUTS = ("all", "last_layer")


class CondLinear(nn.Module):
    """``Linear(concat(x_1, ..., x_k))`` computed as ``sum_i W_i x_i + b``.

    The same function as concatenating, but each part is projected at its own size and the sum
    broadcasts, so a part that is constant over time or agents (z per sequence, h_state per step)
    is projected once instead of once per row. A part may be None (skipped, e.g. no z).

    :param in_dims: sizes of the parts (0 for a part that is never given).
    :param out_dim: output size.
    """

    def __init__(self, in_dims: list[int], out_dim: int) -> None:
        super().__init__()
        # the first part carries the bias; a size-0 part is a placeholder
        self.parts = nn.ModuleList(
            [nn.Linear(d, out_dim, bias=(i == 0)) if d else nn.Identity() for i, d in enumerate(in_dims)]
        )
        self.in_dims = in_dims

    def forward(self, *xs: th.Tensor | None) -> th.Tensor:
        out = None
        for layer, dim, x in zip(self.parts, self.in_dims, xs, strict=True):
            if dim and x is not None:
                out = layer(x) if out is None else out + layer(x)
        return out


class CondMLP(nn.Module):
    """Two-layer MLP on concatenated parts: ``Linear(ReLU(CondLinear(parts)))``, and with ``out_z_dim`` a part
    that only the output layer reads: ``Linear(concat(ReLU(CondLinear(parts)), z_out))``."""

    def __init__(self, in_dims: list[int], hidden: int, out_dim: int, out_z_dim: int = 0) -> None:
        super().__init__()
        self.inp = CondLinear(in_dims, hidden)
        self.out = nn.Linear(hidden, out_dim)
        if out_z_dim:
            self.out_z = nn.Linear(out_z_dim, out_dim, bias=False)

    def forward(self, *xs: th.Tensor | None, z_out: th.Tensor | None = None) -> th.Tensor:
        y = self.out(th.relu(self.inp(*xs)))
        return y + self.out_z(z_out) if z_out is not None and hasattr(self, "out_z") else y


def _present(tokens: th.Tensor) -> th.Tensor:
    """An entity is absent when its token is all zeros (docs/design.md, entity layouts)."""
    return tokens.abs().sum(-1) > 0


def _softmax(x: th.Tensor) -> th.Tensor:
    """Softmax over the last axis, written out: ``th.softmax`` over a handful of entities is ~4x slower on CPU.

    The max is a constant shift (it cancels in the ratio), so it needs no gradient.
    """
    e = (x - x.detach().amax(-1, keepdim=True)).exp()
    return e / e.sum(-1, keepdim=True)


def _contiguous_split(parts: tuple) -> tuple:
    """Make the slices of ``layout.split_obs`` / ``split_state`` contiguous (tensors and dicts of tensors).

    ``nn.Linear`` on a strided slice ``[B, T, N, w]`` cannot fold the leading axes into one matrix
    product and falls back to a batched product with the weight expanded per row: several times slower
    than copying the (small) token arrays once. The same holds for an expanded z (stride 0).
    """
    return tuple({k: v.contiguous() for k, v in p.items()} if isinstance(p, dict) else p.contiguous() for p in parts)


# rows per chunk of :class:`_PooledAttention`: a chunk's embeddings ``[rows, N, E]`` stay near 1 MB, in cache
_CHUNK_BYTES = 1 << 20


class _PooledAttention(th.autograd.Function):
    """Attention of query rows over their own embedded entities, pooled, without keeping the embeddings.

    For row ``r``: ``e_rj = ReLU(W x_rj)``, ``a_rh = softmax_j(qk_rh . e_rj)`` over the present tokens (zero
    elsewhere, and everywhere when none is present), outputs ``pooled_rh = sum_j a_rhj e_rj`` and ``mass_rh =
    sum_j a_rhj``. The embeddings ``[R, N, E]`` are the largest tensors of an update and each row reads only
    its own, so rows go in chunks that stay in cache, and the backward pass recomputes each chunk's
    embeddings (a product of width ``K``, the few token features) instead of storing and re-reading them.
    Only the attention weights ``[R, H, N]`` are kept. The same function as the eager composition
    (``tests/test_fused_attention.py`` checks values and gradients against a plain one).
    """

    @staticmethod
    @th.amp.custom_fwd(device_type="cpu", cast_inputs=th.float32)  # memory-bound: reduced precision buys little here
    def forward(ctx, tokens: th.Tensor, weight: th.Tensor, qk: th.Tensor, present: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        # tokens [R, N, K] (with the bias columns, EntityEmbedding.augmented), weight [E, K], qk [R, H, E], present [R, N]
        rows, n_tokens, _ = tokens.shape
        chunk = max(1, _CHUNK_BYTES // max(1, n_tokens * weight.shape[0] * tokens.element_size()))
        weights = qk.new_empty(rows, qk.shape[1], n_tokens)
        pooled = qk.new_empty(qk.shape)
        absent = ~present.unsqueeze(1)
        for start in range(0, rows, chunk):
            part = slice(start, start + chunk)
            emb = th.matmul(tokens[part], weight.T).relu_()
            scores = th.bmm(qk[part], emb.transpose(1, 2)).masked_fill_(absent[part], MASKED_LOGIT)
            a = scores.sub_(scores.amax(-1, keepdim=True)).exp_()
            a.div_(a.sum(-1, keepdim=True)).masked_fill_(absent[part], 0.0)
            weights[part] = a
            th.bmm(a, emb, out=pooled[part])
        ctx.save_for_backward(tokens, weight, qk, weights)
        ctx.chunk = chunk
        return pooled, weights.sum(-1)

    @staticmethod
    @th.amp.custom_bwd(device_type="cpu")
    @th.autograd.function.once_differentiable
    def backward(ctx, grad_pooled: th.Tensor, grad_mass: th.Tensor) -> tuple[th.Tensor | None, ...]:
        tokens, weight, qk, weights = ctx.saved_tensors
        rows, n_tokens, width = tokens.shape
        grad_pooled = grad_pooled.contiguous()
        grad_weight_t = weight.new_zeros(width, weight.shape[0])  # [K, E]: the fast product orientation
        grad_qk = th.empty_like(qk) if ctx.needs_input_grad[2] else None
        grad_tokens = th.empty_like(tokens) if ctx.needs_input_grad[0] else None
        for start in range(0, rows, ctx.chunk):
            part = slice(start, start + ctx.chunk)
            x = tokens[part]
            emb = th.matmul(x, weight.T).relu_()
            a, g_pooled = weights[part], grad_pooled[part]
            # through pooled = a @ emb, then the softmax (zero weight: zero gradient); mass = sum(a) is 1, or 0
            # when nothing is present, whatever the scores: nothing flows back from it
            g_a = th.bmm(g_pooled, emb.transpose(1, 2))
            g_scores = g_a.sub_((a * g_a).sum(-1, keepdim=True)).mul_(a)
            if grad_qk is not None:
                th.bmm(g_scores, emb, out=grad_qk[part])
            # both uses of emb: a^T g_pooled + g_scores^T qk (one head: broadcast products, faster than a product of
            # width 2), then through the ReLU
            if a.shape[1] == 1:
                g_emb = th.addcmul(a.transpose(1, 2) * g_pooled, g_scores.transpose(1, 2), qk[part])
            else:
                g_emb = th.bmm(th.cat([a, g_scores], 1).transpose(1, 2), th.cat([g_pooled, qk[part]], 1))
            # ReLU's own backward kernel: a boolean mask (masked_fill with emb == 0) is ~30x slower on CPU
            g_emb = th.ops.aten.threshold_backward(g_emb, emb, 0.0)
            grad_weight_t.addmm_(x.reshape(-1, width).T, g_emb.view(-1, g_emb.shape[-1]))
            if grad_tokens is not None:
                th.matmul(g_emb, weight, out=grad_tokens[part])
        return grad_tokens, grad_weight_t.T, grad_qk, None


class _MeanSelfAttention(th.autograd.Function):
    """Self-attention of every token over the tokens of its row, averaged over the present queries, pooled.

    For row ``r`` with ``qk [R, N * H, E]`` (token-major, then head), embeddings ``emb [R, N, E]`` and the mean's
    weights ``row [R, N]`` (no gradient): ``a_rihj = softmax_j(qk_rih . emb_rj)`` over the present tokens (zero
    elsewhere), ``mean_rhj = sum_i row_ri a_rihj``, and the outputs ``pooled_rh = sum_j mean_rhj emb_rj`` and ``mass_rh
    = sum_j mean_rhj``. The backward pass is written out for these shapes: the mean's gradient is the same for every
    query, so the softmax's backward is a few passes over ``[R, N * H, N]``; the products read ``qk`` and ``emb`` as
    stored, and with one head the pooling's gradient is a broadcast product, not a batch of rank-1 products (which
    torch runs one row at a time). The same function as :meth:`EntityAttention.weights`, the mean and ``mean @ emb``
    (``tests/test_fused_attention.py``).
    """

    @staticmethod
    @th.amp.custom_fwd(device_type="cpu")
    def forward(ctx, qk: th.Tensor, emb: th.Tensor, present: th.Tensor, row: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        rows, n_tokens, _ = emb.shape
        n_heads = qk.shape[1] // n_tokens
        scores = th.bmm(qk, emb.transpose(1, 2)).masked_fill_(~present.unsqueeze(1), MASKED_LOGIT)
        a = scores.sub_(scores.amax(-1, keepdim=True)).exp_()
        a.div_(a.sum(-1, keepdim=True)).mul_(present.unsqueeze(1))  # [R, N * H, N]
        row = row.to(a.dtype)
        mean = th.bmm(row.unsqueeze(1), a.view(rows, n_tokens, n_heads * n_tokens)).view(rows, n_heads, n_tokens)
        ctx.save_for_backward(qk, emb, a, row, mean)
        return th.bmm(mean, emb), mean.sum(-1)

    @staticmethod
    @th.amp.custom_bwd(device_type="cpu")
    @th.autograd.function.once_differentiable
    def backward(ctx, grad_pooled: th.Tensor, grad_mass: th.Tensor) -> tuple[th.Tensor | None, ...]:
        qk, emb, a, row, mean = ctx.saved_tensors
        rows, n_tokens, _ = emb.shape
        n_heads = qk.shape[1] // n_tokens
        grad_pooled = grad_pooled.to(a.dtype).contiguous()
        # mass is 1, or 0 without a present token, whatever the scores: nothing flows back from it
        g_mean = th.bmm(emb, grad_pooled.transpose(1, 2)).transpose(1, 2).contiguous()  # [R, H, N]
        # one head: a broadcast product (bmm runs a batch of rank-1 products one row at a time)
        mean_t = mean.transpose(1, 2)
        grad_emb = mean_t * grad_pooled if n_heads == 1 else th.bmm(mean_t, grad_pooled)
        a4 = a.view(rows, n_tokens, n_heads, n_tokens)
        g = g_mean.unsqueeze(1)  # [R, 1, H, N]: every query's weights get it, times the query's row weight
        # softmax: g_scores = a * (g - sum_j a g); absent keys have a = 0, absent queries row = 0
        g_scores = (g - (a4 * g).sum(-1, keepdim=True)).mul_(a4).mul_(row.view(rows, n_tokens, 1, 1))
        g_scores = g_scores.view(rows, n_tokens * n_heads, n_tokens)
        grad_qk = th.bmm(g_scores, emb) if ctx.needs_input_grad[0] else None
        grad_emb = grad_emb.baddbmm_(g_scores.transpose(1, 2), qk) if ctx.needs_input_grad[1] else None
        return grad_qk, grad_emb, None, None


class EntityEmbedding(nn.Module):
    """Per-type entity embeddings ``e_j = ReLU(W^g x_j + b^g)`` for every token ``x_j`` of type ``g``.

    The input layer of the paper's MLP_K / MLP_V (Section 2.2): keys and values are read from these
    embeddings, not from the raw tokens. On raw tokens an attention score is linear in a relative
    offset, so it can prefer "the most eastward landmark" but never "the nearest"; after a ReLU
    layer per type it can (``tests/test_policies.py`` has the supervised probe).

    :param groups: the entity groups (names and widths; counts come from each task).
    :param embed_dim: embedding size.
    """

    def __init__(self, groups: tuple[EntityGroup, ...], embed_dim: int) -> None:
        super().__init__()
        self.embed = nn.ModuleDict({module_key(g.name): nn.Linear(g.width, embed_dim) for g in groups})

    def forward(self, tokens: dict[str, th.Tensor], groups: tuple[EntityGroup, ...]) -> tuple[th.Tensor, th.Tensor]:
        """``{type: [..., N_g, w_g]}`` -> ``(embeddings [..., N, E], present [..., N])``, types in ``groups`` order."""
        emb = th.relu(th.cat([self.embed[module_key(g.name)](tokens[g.name]) for g in groups], dim=-2))
        present = th.cat([_present(tokens[g.name]) for g in groups], dim=-1)
        return emb, present

    def augmented(self, tokens: dict[str, th.Tensor], groups: tuple[EntityGroup, ...]) -> tuple[th.Tensor, th.Tensor]:
        """Every type's layer as one: ``(x [..., N, K], W [E, K])`` with ``ReLU(x @ W.T)`` = :meth:`forward`'s embeddings.

        Token ``j`` of type ``g`` holds its features in the columns of ``W^g`` and a 1 in the column of ``b^g``,
        zeros elsewhere: one product embeds every token, with no per-type outputs to concatenate.
        """
        layers = [self.embed[module_key(g.name)] for g in groups]
        weight = th.cat([layer.weight for layer in layers] + [layer.bias.unsqueeze(1) for layer in layers], dim=1)
        first = next(iter(tokens.values()))
        x = first.new_zeros(*first.shape[:-2], sum(g.count for g in groups), weight.shape[1])
        row, col = 0, 0
        for i, g in enumerate(groups):
            x[..., row : row + g.count, col : col + g.width] = tokens[g.name]
            x[..., row : row + g.count, sum(h.width for h in groups) + i] = 1.0
            row, col = row + g.count, col + g.width
        return x, weight

    def attend(
        self, tokens: dict[str, th.Tensor], groups: tuple[EntityGroup, ...], qk: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """Attention of each row's queries over that row's embedded tokens, pooled: ``(pooled [..., H, E], mass [..., H])``.

        ``pooled = a @ emb`` and ``mass = a.sum(-1)`` with ``a = EntityAttention.weights(qk, *forward(tokens))``,
        without materialising the embeddings (:class:`_PooledAttention`).

        :param tokens: ``{type: [..., N_g, w_g]}``.
        :param groups: the types, in token order.
        :param qk: ``[..., H, E]`` query rows in embedding space (:meth:`EntityAttention.query_key_map`).
        """
        x, weight = self.augmented(tokens, groups)
        present = th.cat([_present(tokens[g.name]) for g in groups], dim=-1)
        lead = qk.shape[:-2]
        pooled, mass = _PooledAttention.apply(
            x.reshape(-1, *x.shape[-2:]), weight, qk.reshape(-1, *qk.shape[-2:]), present.reshape(-1, present.shape[-1])
        )
        return pooled.view(*lead, *pooled.shape[1:]), mass.view(*lead, mass.shape[-1])


def _group_slice(groups: tuple[EntityGroup, ...], name: str) -> slice:
    """Where group ``name``'s tokens sit among the concatenated tokens of ``groups``."""
    start = 0
    for g in groups:
        if g.name == name:
            return slice(start, start + g.count)
        start += g.count
    raise KeyError(name)


class EntityAttention(nn.Module):
    """Multi-head scaled dot-product attention from query vectors over embedded entities.

    Head h: ``q_h = W_q^h x + b_q^h``, ``K_hj = W_k^h e_j``, ``V_hj = W_v^h e_j + b_v^h`` and
    ``out_h = softmax(q_h K_h^T / sqrt(d_h)) V_h``; the output is ``[out_1, ..., out_H]``. (A key bias
    would add ``q_h . b_k^h`` to every score of a query alike and cancel in the softmax: there is none.)

    Computed folded, the same function with fewer wide products: the query goes straight into
    embedding space, ``qk_h = W_k^h^T q_h / sqrt(d_h)`` (:meth:`query_key_map`), so the scores are one
    product with the embeddings and no key is ever formed; and since ``sum_j a_hj V_hj =
    W_v^h (sum_j a_hj e_j) + b_v^h sum_j a_hj``, values are applied to the pooled embeddings once per
    query (:meth:`outputs`), or folded into the next linear layer (:meth:`folded_output`). Absent
    (all-zero) tokens get no weight; with none present a head's output is zero.

    :param query_dim: size of the vectors the queries are made from.
    :param embed_dim: size of the entity embeddings.
    :param attn_dim: size of queries and keys, over all heads.
    :param n_heads: number of heads (divides ``attn_dim`` and ``value_dim``).
    :param value_dim: size of the output, over all heads.
    """

    def __init__(self, query_dim: int, embed_dim: int, attn_dim: int, n_heads: int, value_dim: int) -> None:
        super().__init__()
        if attn_dim % n_heads or value_dim % n_heads:
            raise ValueError(f"n_heads={n_heads} must divide attn_dim={attn_dim} and value_dim={value_dim}")
        self.n_heads, self.embed_dim = n_heads, embed_dim
        self.head_dim, self.value_head_dim = attn_dim // n_heads, value_dim // n_heads
        self.query = nn.Linear(query_dim, attn_dim)
        self.key = nn.Linear(embed_dim, attn_dim, bias=False)
        self.value = nn.Linear(embed_dim, value_dim)

    def query_key_map(self) -> tuple[th.Tensor, th.Tensor]:
        """``(W [H * E, query_dim], b [H * E])`` with ``linear(x, W, b)`` = every head's ``W_k^h^T q_h / sqrt(d_h)``."""
        h, d, e = self.n_heads, self.head_dim, self.embed_dim
        w_q = self.query.weight.view(h, d, -1)
        w_k = self.key.weight.view(h, d, e) / math.sqrt(d)
        weight = th.einsum("hde,hdq->heq", w_k, w_q).reshape(h * e, -1)
        bias = th.einsum("hde,hd->he", w_k, self.query.bias.view(h, d)).reshape(h * e)
        return weight, bias

    def weights(self, qk: th.Tensor, emb: th.Tensor, present: th.Tensor) -> th.Tensor:
        """Attention weights ``[..., R, N]`` of query rows ``qk [..., R, E]`` (from :meth:`query_key_map`) over
        ``emb [..., N, E]`` (``present [..., N]``); zero for absent tokens."""
        scores = qk @ emb.transpose(-1, -2)
        present = present.unsqueeze(-2)
        return _softmax(scores.masked_fill(~present, MASKED_LOGIT)) * present

    def value_maps(self) -> tuple[th.Tensor, th.Tensor]:
        """``(W_v [H, d_v, E], b_v [H, d_v])``, the value map of each head."""
        h = self.n_heads
        return self.value.weight.view(h, self.value_head_dim, -1), self.value.bias.view(h, self.value_head_dim)

    def outputs(self, pooled: th.Tensor, mass: th.Tensor) -> th.Tensor:
        """The attention output ``[..., value_dim]`` from each head's pooled embeddings ``sum_j a_hj e_j``
        ``[..., H, E]`` and weight mass ``sum_j a_hj`` ``[..., H]`` (1, or 0 when nothing is present)."""
        w_v, b_v = self.value_maps()
        out = th.einsum("...he,hve->...hv", pooled, w_v) + mass.unsqueeze(-1) * b_v
        return out.flatten(-2)

    def folded_output(self, weight: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """A linear layer ``weight [out, value_dim]`` applied to :meth:`outputs`, folded into the value maps:
        ``(M [out, H * E], c [out, H])`` with ``weight @ outputs(p, s) = linear(p.flatten(-2), M) + linear(s, c)``."""
        w_v, b_v = self.value_maps()
        w = weight.view(weight.shape[0], self.n_heads, self.value_head_dim)
        return th.einsum("ohv,hve->ohe", w, w_v).flatten(1), th.einsum("ohv,hv->oh", w, b_v)


class AgentNetwork(nn.Module):
    """The agent Q-network shared by all agents (paper Figure 2c).

    The own token (with the global features) and every other entity token are embedded by an MLP
    of their type; the own embedding queries the others' (:class:`EntityAttention`). ``[own
    embedding, h, z]`` goes through a linear layer + ReLU (as pymarl's RNN agent) into the GRU; the
    heads read ``[GRU output, z]`` (basic actions) and ``[target embedding, GRU output, z]`` (one Q
    value per target token). With ``z_input="last_layer"`` (the authors' agent) z enters only the heads'
    output layers: the GRU and the heads' hidden layers never see it, so z shifts Q values by a linear term.

    :param layout: layout of one task of the family (token widths, action structure).
    :param z_dim: task representation size, 0 for no z input.
    :param embed_dim: entity embedding size (and the attention's value size).
    :param hidden_dim: GRU hidden size.
    :param attn_dim: query / key size of the attention, over all heads.
    :param n_heads: attention heads.
    :param agent_id_bits: width of the binary agent index appended to the own token (the authors'
        4 bits); 0 for none. Teams of up to ``2 ** agent_id_bits`` agents.
    :param last_action: also read the agent's previous action (pymarl's ``obs_last_action``): its
        basic action, or "acted on a target", one-hot, nothing at an episode's first step. The
        recurrent state then carries it (:meth:`split_state`). Lets an agent see that its move
        failed, e.g. when two agents block each other.
    :param z_input: where z enters: ``"all"`` (the GRU input and the heads) or ``"last_layer"`` (the heads'
        output layers only, as the authors' agent).
    :param attention_per_type: one attention per entity type (allies, landmarks...), each with its own softmax
        over its own tokens, their summaries concatenated into the GRU input, as the authors' agent; default one
        attention over every token, whose landmark share then depends on the team size.
    """

    def __init__(
        self,
        layout: EntityLayout,
        z_dim: int,
        embed_dim: int = 64,
        hidden_dim: int = 64,
        attn_dim: int = 64,
        n_heads: int = 1,
        agent_id_bits: int = 0,
        last_action: bool = False,
        z_input: str = "all",
        attention_per_type: bool = False,
    ) -> None:
        super().__init__()
        if z_input not in Z_INPUTS:
            raise ValueError(f"z_input must be one of {list(Z_INPUTS)}, got {z_input!r}")
        self.z_dim, self.hidden_dim, self.n_heads = z_dim, hidden_dim, n_heads
        self.z_input = z_input
        # the z read by the GRU input and the heads' hidden layers, and the z read by the heads' output layers
        z_in, z_out = (z_dim, 0) if z_input == "all" else (0, z_dim)
        self.agent_id_bits, self.last_action = agent_id_bits, last_action
        self.n_basic_actions = layout.n_basic_actions
        own_in = layout.own_width + layout.obs_global + agent_id_bits
        self.own = nn.Sequential(nn.Linear(own_in, embed_dim), nn.ReLU())
        if last_action:
            # the one-hot previous action's columns of the own token's first layer, as a look-up:
            # row 0 (no previous action) stays zero, rows 1..A the basic actions, A+1 any target action
            self.last_action_embed = nn.Embedding(layout.n_basic_actions + 2, embed_dim, padding_idx=0)
        self.has_entities = len(layout.obs_groups) > 0
        self.attention_per_type = attention_per_type
        # the attentions and the token groups each one reads: one over all groups, or one per group
        self.attention_groups = (
            [(g,) for g in layout.obs_groups] if attention_per_type else [layout.obs_groups] if self.has_entities else []
        )
        if self.has_entities:
            self.entities = EntityEmbedding(layout.obs_groups, embed_dim)
            if attention_per_type:
                attention = {"attn_dim": attn_dim, "n_heads": n_heads, "value_dim": embed_dim}
                self.attentions = nn.ModuleDict(
                    {module_key(g.name): EntityAttention(embed_dim, embed_dim, **attention) for g in layout.obs_groups}
                )
            else:
                self.attention = EntityAttention(embed_dim, embed_dim, attn_dim, n_heads, embed_dim)
        # [own embedding, one summary per attention, z]
        n_summaries = max(1, len(self.attention_groups))
        self.gru_in = CondLinear([embed_dim, *[embed_dim] * n_summaries, z_in], hidden_dim)
        self.gru = nn.GRU(hidden_dim, hidden_dim)
        self.basic_head = CondMLP([hidden_dim, z_in], hidden_dim, layout.n_basic_actions, out_z_dim=z_out)
        self.target_group = layout.target_group
        if self.target_group is not None:
            # a target's Q reads the target's entity embedding (the same MLP of its type)
            self.target_head = CondMLP([embed_dim, hidden_dim, z_in], hidden_dim, 1, out_z_dim=z_out)

    def agent_ids(self, n_agents: int, dtype: th.dtype) -> th.Tensor:
        """``[n_agents, agent_id_bits]``: agent i's index in binary, lowest bit first."""
        if n_agents > 2**self.agent_id_bits:
            bits = max(1, (n_agents - 1).bit_length())
            raise ValueError(
                f"{n_agents} agents do not fit agent_id_bits={self.agent_id_bits} (at most {2**self.agent_id_bits}): "
                f"build the model with policy_kwargs=dict(agent_id_bits={bits}), or 0 for no agent index"
            )
        index = th.arange(n_agents, device=self.gru.weight_hh_l0.device)
        bits = th.arange(self.agent_id_bits, device=index.device)
        return ((index[:, None] >> bits) & 1).to(dtype)

    @property
    def state_dim(self) -> int:
        """Width of an agent's recurrent state: the GRU state, then the previous action with ``last_action``."""
        return self.hidden_dim + int(self.last_action)

    def initial_state(self, n: int) -> th.Tensor:
        """Recurrent state of ``n`` agents at the start of an episode (zeros): ``[1, n, state_dim]``."""
        return th.zeros(1, n, self.state_dim, device=self.gru.weight_hh_l0.device)

    def split_state(self, state: th.Tensor) -> tuple[th.Tensor, th.Tensor | None]:
        """``(GRU state [1, n, hidden_dim], previous action code [n] or None)`` of a recurrent state.

        The code is 0 before an episode's first action (a zeroed state), else the action + 1.
        """
        if not self.last_action:
            return state, None
        return state[..., : self.hidden_dim].contiguous(), state[0, :, self.hidden_dim].round().long()

    def join_state(self, hidden: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The recurrent state after the agents took ``actions`` (``[n]`` int): GRU state + action code."""
        if not self.last_action:
            return hidden
        return th.cat([hidden, (actions.to(hidden.dtype) + 1.0).view(1, -1, 1)], dim=-1)

    def previous_actions(self, actions: th.Tensor) -> th.Tensor | None:
        """Previous action codes ``[B, T+1, n]`` for a batch of whole episodes' actions ``[B, T, n]``
        (None without ``last_action``: the network does not read them)."""
        return nn.functional.pad(actions + 1, (0, 0, 1, 0)) if self.last_action else None

    def forward(
        self,
        obs: th.Tensor,
        layout: EntityLayout,
        z: th.Tensor | None,
        hidden: th.Tensor | None = None,
        prev_actions: th.Tensor | None = None,
    ) -> tuple[th.Tensor, th.Tensor]:
        """Q values of every action for a batch of sequences.

        :param obs: ``[B, T, n_agents, obs_dim]``.
        :param layout: the task's layout (how to split ``obs``).
        :param z: ``[B, z_dim]`` task representation per sequence, or None without z.
        :param hidden: GRU state ``[1, B * n_agents, hidden_dim]`` (zeros when None).
        :param prev_actions: with ``last_action``, the previous action codes ``[B, T, n_agents]``
            (0: none, else action + 1; :meth:`previous_actions`); None: none at any step.
        :return: ``(q [B, T, n_agents, n_actions], hidden [1, B * n_agents, hidden_dim])``
        """
        b, t, n, _ = obs.shape
        own, groups, glob = _contiguous_split(layout.split_obs(obs))
        z = z.contiguous() if z is not None else None
        own_in = [own, glob] if layout.obs_global else [own]
        if self.agent_id_bits:
            own_in.append(self.agent_ids(n, own.dtype).expand(b, t, n, self.agent_id_bits))
        e_own = self.own[0](th.cat(own_in, dim=-1) if len(own_in) > 1 else own)
        if self.last_action:
            codes = th.zeros(b, t, n, dtype=th.long, device=obs.device) if prev_actions is None else prev_actions
            e_own = e_own + self.last_action_embed(codes.clamp(max=self.n_basic_actions + 1))
        e_own = th.relu(e_own)
        z_seq = z[:, None, None, :] if (self.z_dim and z is not None) else None  # broadcasts over T and agents
        # z where z_input puts it: the GRU input and hidden layers, or the output layers only
        z_hid, z_out = (z_seq, None) if self.z_input == "all" else (None, z_seq)
        x = self.gru_in.parts[0](e_own)
        for k, family_groups in enumerate(self.attention_groups):
            # this attention's groups of the task (counts are the task's), in the layout's order
            task_groups = tuple(g for g in layout.obs_groups if any(g.name == f.name for f in family_groups))
            attention = self.attentions[module_key(family_groups[0].name)] if self.attention_per_type else self.attention
            qk = nn.functional.linear(e_own, *attention.query_key_map()).view(b, t, n, self.n_heads, -1)
            n_tokens = sum(g.count for g in task_groups)
            if b * t * n * n_tokens * qk.shape[-1] * qk.element_size() > _CHUNK_BYTES:
                pooled, mass = self.entities.attend(groups, task_groups, qk)  # [B, T, n, H, E], [B, T, n, H]
            else:  # a few rows (acting): the embeddings fit in cache as they are, one product each is cheaper
                emb, present = self.entities(groups, task_groups)  # [B, T, n, N, E]
                weights = attention.weights(qk, emb, present)  # [B, T, n, H, N]
                pooled, mass = weights @ emb, weights.sum(-1)
            # h feeds only gru_in: its value maps fold into gru_in's weight (one product at E per head)
            w_h, c_h = attention.folded_output(self.gru_in.parts[1 + k].weight)
            x = x + nn.functional.linear(pooled.flatten(-2), w_h) + nn.functional.linear(mass, c_h)
        if z_hid is not None:
            x = x + self.gru_in.parts[-1](z_hid)
        x = th.relu(x)
        # one nn.GRU call over the whole sequence, time-major (nn.GRU's own layout: no transposes inside):
        # [B, T, n, H] -> [T, B * n, H]; the output goes back as a view [B, T, n, H]
        x = x.transpose(0, 1).reshape(t, b * n, self.hidden_dim)
        out, hidden = self.gru(x, hidden)
        # contiguous for the heads: nn.Linear on the transposed view would fall back to a batched product
        g = out.view(t, b, n, self.hidden_dim).transpose(0, 1).contiguous()
        q = self.basic_head(g, z_hid, z_out=z_out)
        if self.target_group is not None and layout.n_targets > 0:
            # the targets' embeddings (the attention never holds them all: _PooledAttention)
            e_tgt = th.relu(self.entities.embed[module_key(self.target_group)](groups[self.target_group]))
            z_hid_tgt, z_out_tgt = (z.unsqueeze(-2) if z is not None else None for z in (z_hid, z_out))
            q_tgt = self.target_head(e_tgt, g.unsqueeze(-2), z_hid_tgt, z_out=z_out_tgt).squeeze(-1)
            q = th.cat([q, q_tgt], dim=-1)
        return q, hidden


class AttentionMixer(nn.Module):
    """Monotonic mixer whose hypernetworks read attention-pooled state entity tokens (paper Figure 2a).

    Every state token is embedded by an MLP of its type; self-attention over the embeddings, averaged
    over the present tokens, gives ``h_state``; agent i's first-layer weights come from ``[h_state, z,
    agent i's embedding]``.

    :param layout: layout of one task of the family.
    :param z_dim: task representation size, 0 for no z input.
    :param embed_dim: mixing hidden size (QMIX's ``mixing_embed_dim``).
    :param hypernet_dim: hidden size of the hypernetworks, the state embeddings and the state attention.
    :param attn_dim: query / key size of the state attention, over all heads.
    :param n_heads: attention heads.
    """

    def __init__(
        self,
        layout: EntityLayout,
        z_dim: int,
        embed_dim: int = 32,
        hypernet_dim: int = 64,
        attn_dim: int = 64,
        n_heads: int = 1,
    ) -> None:
        super().__init__()
        self.z_dim, self.embed_dim, self.n_heads = z_dim, embed_dim, n_heads
        self.flat = layout.agent_state_group is None
        if self.flat:
            # standard QMIX: hypernetworks of the flat state; tied to the team size of the layout
            cond = [layout.state_dim, z_dim]
            self.hyper_w1 = CondMLP(cond, hypernet_dim, layout.n_agents * embed_dim)
        else:
            self.agent_group = layout.agent_state_group
            self.entities = EntityEmbedding(_state_tokens(layout), hypernet_dim)
            self.attention = EntityAttention(hypernet_dim, hypernet_dim, attn_dim, n_heads, hypernet_dim)
            cond = [hypernet_dim, z_dim]
            # [h_state, z, agent i's state embedding] -> agent i's first-layer weights
            self.hyper_w1 = CondMLP([*cond, hypernet_dim], hypernet_dim, embed_dim)
        self.hyper_b1 = CondLinear(cond, embed_dim)
        self.hyper_w2 = CondMLP(cond, hypernet_dim, embed_dim)
        self.hyper_v = CondMLP(cond, embed_dim, 1)

    def forward(self, agent_qs: th.Tensor, state: th.Tensor, layout: EntityLayout, z: th.Tensor | None) -> th.Tensor:
        """Mix ``agent_qs [B, T, n]`` given ``state [B, T, S]`` into ``Q_tot [B, T]``."""
        b, t, n = agent_qs.shape
        z = z.contiguous() if z is not None else None
        z_seq = z[:, None, :] if (self.z_dim and z is not None) else None  # broadcasts over T
        if self.flat:
            cond = state
            w1 = self.hyper_w1(cond, z_seq).abs().view(b, t, n, self.embed_dim)
        else:
            cond, e_agents = self._state_embedding(state, layout)
            z_agents = z_seq.unsqueeze(-2) if z_seq is not None else None
            w1 = self.hyper_w1(cond.unsqueeze(-2), z_agents, e_agents).abs()
        hidden = nn.functional.elu((agent_qs.unsqueeze(-1) * w1).sum(-2) + self.hyper_b1(cond, z_seq))
        w2 = self.hyper_w2(cond, z_seq).abs()
        return (hidden * w2).sum(-1) + self.hyper_v(cond, z_seq).squeeze(-1)

    def _state_embedding(self, state: th.Tensor, layout: EntityLayout) -> tuple[th.Tensor, th.Tensor]:
        """``(h_state [B, T, d], agent state token embeddings [B, T, n, d])``."""
        groups = _state_tokens(layout)
        tokens, glob = _contiguous_split(layout.split_state(state))
        if layout.state_global:
            tokens = {**tokens, _GLOBAL: glob.unsqueeze(-2)}
        emb, present = self.entities(tokens, groups)  # [B, T, N, d]
        b, t, n_tokens, _ = emb.shape
        qk = nn.functional.linear(emb, *self.attention.query_key_map())  # every token queries, every head
        # the mean over present tokens of their attention outputs = one attention with the mean weights
        row = present.to(emb.dtype)
        row = row / row.sum(-1, keepdim=True).clamp(min=1.0)
        flat = (b * t, n_tokens)
        pooled, mass = _MeanSelfAttention.apply(
            qk.view(b * t, n_tokens * self.n_heads, -1), emb.view(*flat, -1), present.view(flat), row.view(flat)
        )
        h_state = self.attention.outputs(pooled.view(b, t, *pooled.shape[1:]), mass.view(b, t, -1))
        # contiguous for hyper_w1 (see _contiguous_split)
        return h_state, emb[..., _group_slice(groups, self.agent_group), :].contiguous()


_GLOBAL = "_global"


def _state_tokens(layout: EntityLayout) -> tuple[EntityGroup, ...]:
    """The state's entity groups, with the global features (if any) as one more token."""
    if layout.state_global:
        return (*layout.state_groups, EntityGroup(_GLOBAL, 1, layout.state_global))
    return layout.state_groups
