#!/usr/bin/env python3
"""Reference latency: valuerl's consistency policy network re-implemented in PyTorch.

A twin of `ConsistencyNet` (`crates/valuerl-policy/src/model.rs`, layers of `crates/valuerl-nn`)
with the same parameters; no camera views (the low-dim presets have `use_images: false`).
Measures batch-1 action-chunk latency on one CPU thread under `torch.inference_mode()` as
`Policy::predict_action_chunk` samples: the context once per chunk, then (a) one-step
consistency: one `denoise` of sigma_max * N(0, I) at sigma_max; (b) DDIM: k `denoise` calls on
the Karras grid (sigma_max .. sigma_min, rho 7), x <- x0 + (s_next / s)(x - x0), last s_next = 0.
Prints one JSON line {"torch_version", "threads", "params", "one_step_ms", "ddim_ms", ...} on
stdout and the parameter count per top-level module (for comparison with Rust's) on stderr.

Usage: python bench/policy_torch.py [--calls N] [--warmup N] [--ddim-steps K] [model options]
(defaults: the `low-dim` preset of `crates/valuerl-policy/src/config.rs`).
"""
import argparse
import json
import math
import os
import sys
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

VOCAB = 259  # ByteTokenizer::VOCAB: 3 specials + 256 bytes
BOS, EOS = 1, 2  # PAD = 0 (never needed: one prompt, no padding)
SIGMA_MIN, SIGMA_MAX, SIGMA_DATA, RHO = 0.002, 80.0, 0.5, 7.0  # ConsistencyConfig::default()


def linear(i, o):
    """valuerl-nn Linear: weight [o, i] Xavier-uniform, bias [o] zeros."""
    lin = nn.Linear(i, o)
    nn.init.xavier_uniform_(lin.weight)
    nn.init.zeros_(lin.bias)
    return lin


def layer_norm(d):  # valuerl-nn LayerNorm::new: weight + bias [d], eps 1e-6
    return nn.LayerNorm(d, eps=1e-6)


def normal_param(*shape):  # Init::Normal { std: 0.02 }
    return nn.Parameter(torch.randn(*shape) * 0.02)


def mask_to_bias(mask):
    """[b, t] (1 keep, 0 pad) -> additive [b, 1, 1, t] for the attention scores."""
    b, t = mask.shape
    return ((mask - 1.0) * 1e9).view(b, 1, 1, t)


class MultiHeadAttention(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        assert heads > 0 and dim % heads == 0, f"heads {heads} must divide width {dim}"
        self.heads, self.dim = heads, dim
        self.q_proj, self.k_proj = linear(dim, dim), linear(dim, dim)
        self.v_proj, self.out_proj = linear(dim, dim), linear(dim, dim)

    def split(self, x):
        b, t, _ = x.shape
        return x.view(b, t, self.heads, self.dim // self.heads).transpose(1, 2)

    def forward(self, q_in, kv_in, bias=None):
        b, tq, _ = q_in.shape
        q = self.split(self.q_proj(q_in))
        k, v = self.split(self.k_proj(kv_in)), self.split(self.v_proj(kv_in))
        # softmax(q k^T / sqrt(head_dim) + bias) v, as attention.rs
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        return self.out_proj(o.transpose(1, 2).reshape(b, tq, self.dim))


class Mlp(nn.Module):
    def __init__(self, dim, hidden, out=None):
        super().__init__()
        self.fc1, self.fc2 = linear(dim, hidden), linear(hidden, out or dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class Block(nn.Module):
    """Pre-norm block: x += self_attn(layer_norm1(x), mask);
    [CrossBlock only: x += cross_attn(layer_norm_cross(x), context, context mask)];
    x += mlp(layer_norm2(x)). Parameter names as attention.rs."""

    def __init__(self, dim, heads, hidden, cross=False):
        super().__init__()
        self.layer_norm1, self.self_attn = layer_norm(dim), MultiHeadAttention(dim, heads)
        if cross:
            self.layer_norm_cross = layer_norm(dim)
            self.cross_attn = MultiHeadAttention(dim, heads)
        self.layer_norm2, self.mlp = layer_norm(dim), Mlp(dim, hidden)

    def forward(self, x, self_bias=None, context=None, context_bias=None):
        h = self.layer_norm1(x)
        x = x + self.self_attn(h, h, self_bias)
        if context is not None:
            x = x + self.cross_attn(self.layer_norm_cross(x), context, context_bias)
        return x + self.mlp(self.layer_norm2(x))


class TextEncoder(nn.Module):
    """text.rs: token + position embeddings, pre-norm blocks with the padding mask, final LN."""

    def __init__(self, dim, depth, heads, mlp_ratio, max_len):
        super().__init__()
        self.max_len = max_len
        self.token_embedding = nn.Embedding(VOCAB, dim)
        nn.init.normal_(self.token_embedding.weight, std=0.02)
        self.position_embedding = normal_param(max_len, dim)
        hidden = int(round(dim * mlp_ratio))
        self.layers = nn.ModuleList(Block(dim, heads, hidden) for _ in range(depth))
        self.final_layer_norm = layer_norm(dim)

    def tokenize(self, text):
        """ByteTokenizer::encode for one text: ([1, t] ids, [1, t] mask)."""
        ids = [BOS] + [3 + b for b in text.encode("utf-8")[: max(self.max_len, 2) - 2]] + [EOS]
        return torch.tensor([ids], dtype=torch.long), torch.ones(1, len(ids))

    def forward(self, ids, mask):
        x = self.token_embedding(ids) + self.position_embedding[: ids.shape[1]]
        bias = mask_to_bias(mask)
        for layer in self.layers:
            x = layer(x, bias)
        return self.final_layer_norm(x)


class ConsistencyNet(nn.Module):
    """model.rs: context = blocks(cat[text (pooled), state, env tokens]) -> LN; head = cross
    blocks over action_in(c_in x) + step_pos + sigma_mlp(features) -> LN -> action_out."""

    def __init__(self, a):
        super().__init__()
        w = a.width
        hidden = max(int(round(w * a.mlp_ratio)), 1)
        self.width, self.horizon, self.action_dim = w, a.horizon, a.action_dim
        self.pool_text, self.sigma_half = a.pool_text, a.sigma_features // 2
        self.context_to_actions = bool(a.context_to_actions)
        # Same modules and parameter shapes as ConsistencyNet::new (names follow Rust's).
        self.env_proj = linear(a.env_dim, w) if a.env_dim > 0 else None
        self.text = TextEncoder(a.text_dim, a.text_depth, a.text_heads, a.mlp_ratio,
                                a.text_max_len)
        self.text_proj = linear(a.text_dim, w)
        self.context = nn.ModuleList(Block(w, a.heads, hidden) for _ in range(a.context_layers))
        self.head = nn.ModuleList(Block(w, a.heads, hidden, True) for _ in range(a.head_layers))
        self.state_proj = linear(a.state_dim, w)
        self.context_norm = layer_norm(w)
        self.action_in = linear(a.action_dim, w)
        self.step_pos = normal_param(a.horizon, w)
        self.sigma_mlp = Mlp(a.sigma_features, w, w)  # Mlp::with_out(sigma_features, w, w)
        self.head_norm = layer_norm(w)
        self.action_out = linear(w, a.action_dim)

    def encode_prompt(self, ids, mask):
        """-> (prompt tokens [1, L', W], mask [1, L']); L' = 1 with pool_text."""
        text = self.text_proj(self.text(ids, mask))  # [1, L, W]
        if self.pool_text:  # masked mean over the prompt tokens -> one token
            m = mask.unsqueeze(2)
            text = (text * m).sum(1, keepdim=True) / m.sum(1, keepdim=True).clamp(min=1.0)
            mask = torch.ones(1, 1)
        return text, mask

    def encode_context(self, state, env, ids, mask, prompt=None):
        """-> (context [1, T, W], additive mask bias [1, 1, 1, T]). `prompt`: a cached
        `encode_prompt` result (valuerl's Policy caches the deployment prompt's encoding)."""
        text, mask = prompt if prompt is not None else self.encode_prompt(ids, mask)
        tokens = [text, self.state_proj(state).unsqueeze(1)]
        if self.env_proj is not None:
            tokens.append(self.env_proj(env).unsqueeze(1))
        ctx = torch.cat(tokens, 1)
        full_mask = torch.cat([mask, torch.ones(1, len(tokens) - 1)], 1)
        bias = mask_to_bias(full_mask)
        for blk in self.context:
            ctx = blk(ctx, bias)
        return self.context_norm(ctx), bias

    def sigma_features(self, sigma):
        """[sin(c f_k)] ++ [cos(c f_k)], c = ln(sigma)/4, f_k log-spaced 1..100 (host, f64)."""
        c, n = 0.25 * math.log(max(sigma, 1e-12)), self.sigma_half
        fs = [math.exp(k / (max(n, 2) - 1) * math.log(100.0)) for k in range(n)]
        return torch.tensor([[math.sin(c * f) for f in fs] + [math.cos(c * f) for f in fs]])

    def denoise(self, x, sigma, ctx, bias):
        """Preconditioned clean-chunk estimate x0 [1, H, A] of the noisy chunk x at sigma."""
        sd2, d = SIGMA_DATA ** 2, sigma - SIGMA_MIN
        c_skip = sd2 / (d * d + sd2)
        c_out = d * SIGMA_DATA / math.sqrt(sigma * sigma + sd2)
        c_in = 1.0 / math.sqrt(sigma * sigma + sd2)
        emb = self.sigma_mlp(self.sigma_features(sigma))  # [1, W]
        t = self.action_in(x * c_in) + self.step_pos[: x.shape[1]] + emb.view(1, 1, self.width)
        if self.context_to_actions:  # model.context_to_actions: + masked mean of the context
            keep = (bias.view(bias.shape[0], -1) == 0).to(ctx.dtype).unsqueeze(2)  # [b, T, 1]
            t = t + ((ctx * keep).sum(1) / keep.sum(1).clamp(min=1.0)).unsqueeze(1)
        for blk in self.head:
            t = blk(t, None, ctx, bias)  # head tokens unmasked (x_mask None), context masked
        f = self.action_out(self.head_norm(t))
        return x * c_skip + f * c_out


def karras_sigmas(n):
    """karras.rs: n levels descending from SIGMA_MAX to SIGMA_MIN."""
    if n <= 1:
        return [SIGMA_MAX] * n
    lo, hi = SIGMA_MIN ** (1 / RHO), SIGMA_MAX ** (1 / RHO)
    return [(hi + i / (n - 1) * (lo - hi)) ** RHO for i in range(n)]


def count_params(module):
    return sum(p.numel() for p in module.parameters())


def timed(fn, warmup, calls):
    for _ in range(warmup):
        fn()
    ms = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        ms.append((time.perf_counter() - t0) * 1e3)
    q = torch.tensor(ms, dtype=torch.float64).quantile(
        torch.tensor([0.5, 0.99], dtype=torch.float64))  # linear interpolation, as numpy
    return {"median": round(q[0].item(), 4), "p99": round(q[1].item(), 4)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    # (option, type, default, help); defaults = PolicyConfig::preset("low-dim").model
    for opt, typ, default, hlp in [
        ("width", int, 128, "width W of the context and the action head"),
        ("heads", int, 4, "attention heads of the context and the head"),
        ("context-layers", int, 1, None), ("head-layers", int, 3, None),
        ("mlp-ratio", float, 2.0, "MLP hidden = round(W * ratio); also the text encoder's"),
        ("text-dim", int, 64, None), ("text-depth", int, 1, None), ("text-heads", int, 2, None),
        ("text-max-len", int, 96, None), ("horizon", int, 16, None), ("action-dim", int, 6, None),
        ("state-dim", int, 6, None), ("env-dim", int, 21, "0 = no object-state token"),
        ("sigma-features", int, 32, None), ("ddim-steps", int, 10, "k of the DDIM sampler"),
        ("context-to-actions", int, 1, "1: add the pooled context to the action tokens"),
        ("calls", int, 100, "timed calls per sampler"),
        ("warmup", int, 10, "untimed calls per sampler first"),
        ("prompt", str, "Insert the chip into the slot of the PCB. Quality: High", None),
    ]:
        ap.add_argument("--" + opt, type=typ, default=default, help=hlp)
    ap.add_argument("--pool-text", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--cache-prompt", action=argparse.BooleanOptionalAction, default=True,
                    help="encode the prompt once, as valuerl's Policy does")
    a = ap.parse_args()
    if a.sigma_features < 2 or a.sigma_features % 2:
        raise SystemExit("--sigma-features must be even and at least 2")
    torch.set_num_threads(1)
    torch.manual_seed(0)

    net = ConsistencyNet(a).eval()
    params = count_params(net)
    print(f"pytorch consistency policy: {params} parameters, 1 thread", file=sys.stderr)
    for name, child in net.named_children():
        print(f"  {name:14s} {count_params(child):>9d}", file=sys.stderr)
    for name, p in net.named_parameters(recurse=False):
        print(f"  {name:14s} {p.numel():>9d}", file=sys.stderr)

    gen = torch.Generator().manual_seed(1)
    state = torch.randn(1, a.state_dim, generator=gen)
    env = torch.randn(1, a.env_dim, generator=gen) if a.env_dim > 0 else None
    ids, mask = net.text.tokenize(a.prompt)
    shape = (1, a.horizon, a.action_dim)
    grid = karras_sigmas(a.ddim_steps)

    # As valuerl's Policy: the deployment prompt is encoded once and reused every call.
    with torch.inference_mode():
        cached = net.encode_prompt(ids, mask) if a.cache_prompt else None

    def one_step():
        ctx, bias = net.encode_context(state, env, ids, mask, cached)
        x = torch.randn(shape, generator=gen) * SIGMA_MAX
        return net.denoise(x, SIGMA_MAX, ctx, bias)

    def ddim():
        ctx, bias = net.encode_context(state, env, ids, mask, cached)
        x = torch.randn(shape, generator=gen) * SIGMA_MAX
        x0 = x
        for i, s in enumerate(grid):
            x0 = net.denoise(x, s, ctx, bias)
            s_next = grid[i + 1] if i + 1 < len(grid) else 0.0
            x = x0 + (s_next / s) * (x - x0)
        return x0

    with torch.inference_mode():
        # Sanity: the preconditioning is the identity at sigma_min; the chunk is finite.
        ctx, bias = net.encode_context(state, env, ids, mask)
        x = torch.randn(shape, generator=gen)
        assert (net.denoise(x, SIGMA_MIN, ctx, bias) - x).abs().max() < 1e-5
        assert torch.isfinite(ddim()).all(), "DDIM produced a non-finite chunk"
        one = timed(one_step, a.warmup, a.calls)
        multi = timed(ddim, a.warmup, a.calls)
    multi["steps"] = a.ddim_steps
    print(json.dumps({
        "torch_version": torch.__version__, "threads": 1, "params": params,
        "one_step_ms": one, "ddim_ms": multi, "calls": a.calls, "warmup": a.warmup,
        "prompt_tokens": ids.shape[1], "pool_text": a.pool_text,
        "cache_prompt": a.cache_prompt}))


if __name__ == "__main__":
    main()
