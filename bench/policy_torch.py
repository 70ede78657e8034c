#!/usr/bin/env python3
"""Reference latency and training throughput: valuerl's consistency policy in PyTorch.

A twin of `ConsistencyNet` (`crates/valuerl-policy/src/model.rs`, layers of `crates/valuerl-nn`)
with the same parameters; no camera views (the low-dim presets have `use_images: false`).
Prints one JSON line on stdout and the parameter count per top-level module (for comparison
with Rust's) on stderr. Two modes:

Inference (the default, `--train-steps 0`): batch-1 action-chunk latency on `--threads` (1)
threads under `torch.inference_mode()` as `Policy::predict_action_chunk` samples: the context
once per chunk, then (a) one-step consistency: one `denoise` of sigma_max * N(0, I) at
sigma_max; (b) DDIM: k `denoise` calls on the Karras grid (sigma_max .. sigma_min, rho 7),
x <- x0 + (s_next / s)(x - x0), last s_next = 0. JSON: {"torch_version", "threads",
"params", "one_step_ms", "ddim_ms", ...}.

Training (`--train-steps N`): `--warmup` untimed, then N timed training steps as
`crates/valuerl-policy/src/train.rs` (`PolicyStage::loss`) and the shared loop of
`crates/valuerl-nn/src/trainer.rs` take them: per step a batch of random tensors of the
shapes of valuerl's (normalised state [b, S], object state [b, E], action chunk [b, H, A],
the pad mask of a random start in an episode of `--episode-len` frames; data loading is not
timed), per-sample quality labels replaced by Medium with probability `--quality-dropout`
and the u <= 3 distinct prompts byte-tokenised (the text encoder runs once per distinct
prompt); adjacent noise levels (sigma_i, sigma_i+1) per sample on the descending Karras grid
over [train_sigma_min, sigma_max] of the curriculum's size N(step); x = a + sigma_i eps;
L = L_act + lambda_cons L_cons with L_act = masked MSE(f(x, sigma_i), a) and L_cons =
masked MSE(f(x, sigma_i), sg[f_ema(x0d + (sigma_i+1 / sigma_i)(x - x0d), sigma_i+1)]) (x0d
the detached student estimate, the EMA target's full forward under no_grad); backward,
global-norm gradient clipping, AdamW (beta1 0.9, eps 1e-8, the config's beta2 and decoupled
weight decay on every parameter) at the warm-up + cosine learning rate of the step, then
the EMA target update (and the deployed average with `--average-decay` > 0). JSON:
{"mode": "train", "torch_version", "threads", "params", "steps_per_s", "ms_per_step",
"loss_first", ...}.

Usage: python bench/policy_torch.py [--calls N] [--warmup N] [--ddim-steps K] [model options]
       python bench/policy_torch.py --train-steps N [--threads T] [--batch B] [training options]
(defaults: the `low-dim` preset of `crates/valuerl-policy/src/config.rs`).
"""
import argparse
import copy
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
PAD, BOS, EOS = 0, 1, 2
# ConsistencyConfig::default() (the options below override them)
SIGMA_MIN, SIGMA_MAX, SIGMA_DATA, RHO = 0.002, 80.0, 0.5, 7.0
QUALITIES = ("Low", "Medium", "High")  # Quality::name, index = the dataset label
MEDIUM = 1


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

    def tokenize(self, texts):
        """ByteTokenizer::tokenize: texts (or one text) -> ([u, t] ids, [u, t] mask), padded
        with PAD to the longest."""
        if isinstance(texts, str):
            texts = [texts]
        keep = max(self.max_len, 2) - 2
        seqs = [[BOS] + [3 + b for b in t.encode("utf-8")[:keep]] + [EOS] for t in texts]
        t = max(len(q) for q in seqs)
        ids = [q + [PAD] * (t - len(q)) for q in seqs]
        mask = [[1.0] * len(q) + [0.0] * (t - len(q)) for q in seqs]
        return torch.tensor(ids, dtype=torch.long), torch.tensor(mask)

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
        self.preconditioned = a.parameterization == "preconditioned"
        self.sigma_min, self.sigma_data = a.sigma_min, a.sigma_data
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
        self.modes = a.modes  # model.modes: K candidate chunks and a mode classifier
        self.action_out = linear(w, a.action_dim * a.modes)
        self.mode_head = linear(w, a.modes) if a.modes > 1 else None

    def encode_prompt(self, ids, mask):
        """[u, L] ids and mask -> (prompt tokens [u, L', W], mask [u, L']); L' = 1 with
        pool_text (ConsistencyNet::encode_prompts)."""
        text = self.text_proj(self.text(ids, mask))  # [u, L, W]
        if self.pool_text:  # masked mean over the prompt tokens -> one token
            m = mask.unsqueeze(2)
            text = (text * m).sum(1, keepdim=True) / m.sum(1, keepdim=True).clamp(min=1.0)
            mask = torch.ones(text.shape[0], 1)
        return text, mask

    def encode_context(self, state, env, ids, mask, prompt=None, index=None):
        """state [b, S], env [b, E] -> (context [b, T, W], additive mask bias [b, 1, 1, T]).
        `prompt`: a cached `encode_prompt` result (valuerl's Policy caches the deployment
        prompt's encoding); `index` [b]: each sample's prompt among the u encoded ones (None:
        the one prompt of a batch-1 call)."""
        text, mask = prompt if prompt is not None else self.encode_prompt(ids, mask)
        if index is not None:  # context_with_prompts: index_select of each sample's prompt
            text, mask = text.index_select(0, index), mask.index_select(0, index)
        b = state.shape[0]
        tokens = [text, self.state_proj(state).unsqueeze(1)]
        if self.env_proj is not None:
            tokens.append(self.env_proj(env).unsqueeze(1))
        ctx = torch.cat(tokens, 1)
        full_mask = torch.cat([mask, torch.ones(b, len(tokens) - 1)], 1)
        bias = mask_to_bias(full_mask)
        for blk in self.context:
            ctx = blk(ctx, bias)
        return self.context_norm(ctx), bias

    def sigma_features(self, sigma):
        """sigma (a float: [1, F]; a [b] f64 tensor: [b, F]) -> [sin(c f_k)] ++ [cos(c f_k)],
        c = ln(sigma)/4, f_k log-spaced 1..100, in f64 as Rust computes them on the host."""
        n = self.sigma_half
        if isinstance(sigma, float):  # the inference benchmark's path, host math
            c = 0.25 * math.log(max(sigma, 1e-12))
            fs = [math.exp(k / (max(n, 2) - 1) * math.log(100.0)) for k in range(n)]
            return torch.tensor([[math.sin(c * f) for f in fs] + [math.cos(c * f) for f in fs]])
        f = torch.exp(torch.arange(n, dtype=torch.float64) / (max(n, 2) - 1) * math.log(100.0))
        cf = (0.25 * torch.log(sigma.clamp(min=1e-12))).unsqueeze(1) * f.unsqueeze(0)
        return torch.cat([cf.sin(), cf.cos()], 1).float()

    def precondition(self, sigma):
        """karras::precondition: (c_skip, c_out, c_in) of sigma (a float: floats; a [b] f64
        tensor: [b, 1, 1] f32 columns)."""
        sd2, d = self.sigma_data ** 2, sigma - self.sigma_min
        if isinstance(sigma, float):
            return (sd2 / (d * d + sd2), d * self.sigma_data / math.sqrt(sigma * sigma + sd2),
                    1.0 / math.sqrt(sigma * sigma + sd2))
        col = lambda v: v.float().view(-1, 1, 1)  # noqa: E731
        r = (sigma * sigma + sd2).sqrt()
        return col(sd2 / (d * d + sd2)), col(d * self.sigma_data / r), col(1.0 / r)

    def pooled(self, ctx, bias):
        """Masked mean of the context [b, T, W] -> [b, W] (text::masked_mean_pool)."""
        keep = (bias.view(bias.shape[0], -1) == 0).to(ctx.dtype).unsqueeze(2)  # [b, T, 1]
        return (ctx * keep).sum(1) / keep.sum(1).clamp(min=1.0)

    def mode_logits(self, ctx, bias):
        """ConsistencyNet::mode_logits: [b, K] from the pooled context."""
        return self.mode_head(self.pooled(ctx, bias))

    def denoise(self, x, sigma, ctx, bias, modes=None):
        """Clean-chunk estimate x0 [b, H, A] of mode `modes` [b] (mode 0 when None)."""
        allm = self.denoise_modes(x, sigma, ctx, bias)
        if self.modes == 1:
            return allm[:, 0]
        m = torch.zeros(x.shape[0], dtype=torch.long) if modes is None else modes
        return allm[torch.arange(x.shape[0]), m]

    def denoise_modes(self, x, sigma, ctx, bias):
        """Every mode's clean-chunk estimate [b, K, H, A] of the noisy chunk x [b, H, A] at
        sigma (a float for a batch-1 call, or one f64 value per sample [b]): Consistency
        Policy's x0 = c_skip x + c_out F(c_in x, sigma), or with raw-x0 F(x, sigma) itself."""
        b = x.shape[0]
        if self.preconditioned:
            c_skip, c_out, c_in = self.precondition(sigma)
        emb = self.sigma_mlp(self.sigma_features(sigma))  # [b, W]
        x_in = x * c_in if self.preconditioned else x
        t = self.action_in(x_in) + self.step_pos[: x.shape[1]] + emb.view(b, 1, self.width)
        if self.context_to_actions:  # model.context_to_actions: + masked mean of the context
            t = t + self.pooled(ctx, bias).unsqueeze(1)
        for blk in self.head:
            t = blk(t, None, ctx, bias)  # head tokens unmasked (x_mask None), context masked
        f = self.action_out(self.head_norm(t))  # [b, H, K A]
        f = f.view(b, x.shape[1], self.modes, -1).transpose(1, 2)  # [b, K, H, A]
        if not self.preconditioned:
            return f
        col = lambda c: c.unsqueeze(1) if torch.is_tensor(c) else c  # noqa: E731
        return (x * c_skip).unsqueeze(1) + f * col(c_out)


def karras_sigmas(n, sigma_min=SIGMA_MIN, sigma_max=SIGMA_MAX, rho=RHO):
    """karras.rs: n levels descending from sigma_max to sigma_min."""
    if n <= 1:
        return [sigma_max] * n
    lo, hi = sigma_min ** (1 / rho), sigma_max ** (1 / rho)
    return [(hi + i / (n - 1) * (lo - hi)) ** rho for i in range(n)]


def curriculum_n(a, step):
    """karras::curriculum_n: N grows linearly from n_start to n_end, rounded up."""
    if a.curriculum_steps == 0 or step >= a.curriculum_steps:
        return a.n_end
    n = a.n_start + step / a.curriculum_steps * (a.n_end - a.n_start)
    return min(max(math.ceil(n), a.n_start), a.n_end)


def lr_at(a, step):
    """optim::LrSchedule::lr: linear warm-up from peak / (warmup + 1), then cosine to final."""
    peak, warm = a.lr, a.lr_warmup_steps
    if step < warm:
        init = peak / (warm + 1.0)
        return init + (peak - init) * step / warm
    span = max(a.decay_steps - warm, 0)
    p = 1.0 if span == 0 else min((step - warm) / span, 1.0)
    return a.final_lr + (peak - a.final_lr) * 0.5 * (1.0 + math.cos(math.pi * p))


def masked_mse(x, y, mask):
    """train::masked_mse: sum(mask (x - y)^2) / max(sum(mask) A, 1); mask [b, H, 1]."""
    n = max(mask.sum().item() * x.shape[2], 1.0)
    return ((x - y).square() * mask).sum() / n


def count_params(module):
    return sum(p.numel() for p in module.parameters())


def quantiles(ms):
    q = torch.tensor(ms, dtype=torch.float64).quantile(
        torch.tensor([0.5, 0.99], dtype=torch.float64))  # linear interpolation, as numpy
    return {"median": round(q[0].item(), 4), "p99": round(q[1].item(), 4)}


def timed(fn, warmup, calls):
    for _ in range(warmup):
        fn()
    ms = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        ms.append((time.perf_counter() - t0) * 1e3)
    return quantiles(ms)


def infer(a, net):
    """Batch-1 chunk latency (see the module documentation)."""
    net.eval()
    gen = torch.Generator().manual_seed(1)
    state = torch.randn(1, a.state_dim, generator=gen)
    env = torch.randn(1, a.env_dim, generator=gen) if a.env_dim > 0 else None
    ids, mask = net.text.tokenize(a.prompt)
    shape = (1, a.horizon, a.action_dim)
    grid = karras_sigmas(a.ddim_steps, a.sigma_min, a.sigma_max, a.rho)

    # As valuerl's Policy: the deployment prompt is encoded once and reused every call.
    with torch.inference_mode():
        cached = net.encode_prompt(ids, mask) if a.cache_prompt else None

    def one_step():
        ctx, bias = net.encode_context(state, env, ids, mask, cached)
        x = torch.randn(shape, generator=gen) * a.sigma_max
        return net.denoise(x, a.sigma_max, ctx, bias)

    def ddim():
        ctx, bias = net.encode_context(state, env, ids, mask, cached)
        x = torch.randn(shape, generator=gen) * a.sigma_max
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
        if net.preconditioned:
            assert (net.denoise(x, a.sigma_min, ctx, bias) - x).abs().max() < 1e-5
        assert torch.isfinite(ddim()).all(), "DDIM produced a non-finite chunk"
        one = timed(one_step, a.warmup, a.calls)
        multi = timed(ddim, a.warmup, a.calls)
    multi["steps"] = a.ddim_steps
    return {
        "torch_version": torch.__version__, "threads": a.threads, "params": count_params(net),
        "one_step_ms": one, "ddim_ms": multi, "calls": a.calls, "warmup": a.warmup,
        "prompt_tokens": ids.shape[1], "pool_text": a.pool_text,
        "cache_prompt": a.cache_prompt}


def train(a, net):
    """`--warmup` untimed, then `--train-steps` timed training steps (see the module
    documentation); the twin of one `PolicyStage::loss` + `Trainer::run` step."""
    net.train()
    ema = copy.deepcopy(net).requires_grad_(False)  # the target starts as an exact copy
    average = copy.deepcopy(ema) if a.average_decay > 0 else None
    params, ema_params = list(net.parameters()), list(ema.parameters())
    avg_params = list(average.parameters()) if average is not None else []
    impl = {"default": {}, "foreach": {"foreach": True}, "fused": {"fused": True}}[a.adamw]
    opt = torch.optim.AdamW(params, lr=a.lr, betas=(0.9, a.beta2), eps=1e-8,
                            weight_decay=a.weight_decay, **impl)
    gen = torch.Generator().manual_seed(2)
    b, h, dims = a.batch, a.horizon, a.action_dim
    prompts = [f"{a.instruction} Quality: {q}" for q in QUALITIES]  # prompt::prompt
    losses = []

    def step(done):
        # The batch (random tensors of valuerl's shapes; data loading is not timed) and the
        # prompt of each sample: its label, Medium with probability quality_dropout.
        state = torch.randn(b, a.state_dim, generator=gen)
        env = torch.randn(b, a.env_dim, generator=gen) if a.env_dim > 0 else None
        actions = torch.randn(b, h, dims, generator=gen)
        start = torch.randint(0, a.episode_len, (b, 1), generator=gen)
        mask = ((start + torch.arange(h)) < a.episode_len).float().unsqueeze(2)  # [b, H, 1]
        labels = torch.randint(0, len(QUALITIES), (b,), generator=gen)
        drop = torch.rand(b, generator=gen, dtype=torch.float64) < a.quality_dropout
        labels = torch.where(drop, torch.full_like(labels, MEDIUM), labels).tolist()
        used = list(dict.fromkeys(labels))  # distinct prompts in first-use order, as batch()
        ids, pmask = net.text.tokenize([prompts[q] for q in used])
        index = torch.tensor([used.index(q) for q in labels])
        # Adjacent noise levels on the descending Karras grid of the curriculum's size.
        n = curriculum_n(a, done)
        grid = torch.tensor(karras_sigmas(n, a.train_sigma_min, a.sigma_max, a.rho),
                            dtype=torch.float64)
        i = torch.randint(0, n - 1, (b,), generator=gen)
        s_i, s_next = grid[i], grid[i + 1]
        eps = torch.randn(b, h, dims, generator=gen)
        x = actions + eps * s_i.float().view(b, 1, 1)
        ctx, bias = net.encode_context(state, env, ids, pmask, index=index)
        winners = None
        if a.modes > 1:  # train::winner_take_all and train::mode_cross_entropy
            allm = net.denoise_modes(x, s_i, ctx, bias)  # [b, K, H, A]
            per = ((allm - actions.unsqueeze(1)).square() * mask.unsqueeze(1)).sum((2, 3))
            per = per / (mask.sum((1, 2)) * dims).clamp(min=1.0).unsqueeze(1)  # [b, K]
            winners = per.detach().argmin(1)
            w = torch.full_like(per, a.mode_relax / a.modes)
            w[torch.arange(b), winners] += 1.0 - a.mode_relax
            ce = torch.nn.functional.cross_entropy(net.mode_logits(ctx, bias), winners)
            loss = (per * w).sum() / b + a.mode_loss_weight * ce
            x0 = allm[torch.arange(b), winners]
        else:
            x0 = net.denoise(x, s_i, ctx, bias)
            loss = masked_mse(x0, actions, mask)
        if a.lambda_cons > 0:
            with torch.no_grad():  # Euler step of the detached estimate, the EMA target there
                x0d = x0.detach()
                x_next = x0d + (x - x0d) * (s_next / s_i).float().view(b, 1, 1)
                ectx, ebias = ema.encode_context(state, env, ids, pmask, index=index)
                target = ema.denoise(x_next, s_next, ectx, ebias, winners)
            loss = loss + a.lambda_cons * masked_mse(x0, target, mask)
        value = loss.item()
        assert math.isfinite(value), f"step {done + 1}: training loss {value}"
        opt.zero_grad(set_to_none=True)
        loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(params, a.grad_clip).item()
        assert math.isfinite(norm), f"step {done + 1}: gradient norm {norm}"
        for g in opt.param_groups:
            g["lr"] = lr_at(a, done)
        opt.step()
        with torch.no_grad():  # after_update: ema = d ema + (1 - d) student
            torch._foreach_lerp_(ema_params, params, 1.0 - a.ema_decay)
            if average is not None:  # train::average_decay_at
                d = min(a.average_decay, (2.0 + done) / (11.0 + done))
                torch._foreach_lerp_(avg_params, params, 1.0 - d)
        losses.append(value)

    for done in range(a.warmup):
        step(done)
    ms = []
    t_all = time.perf_counter()
    for done in range(a.warmup, a.warmup + a.train_steps):
        t0 = time.perf_counter()
        step(done)
        ms.append((time.perf_counter() - t0) * 1e3)
    secs = time.perf_counter() - t_all
    return {
        "mode": "train", "torch_version": torch.__version__, "threads": a.threads,
        "params": count_params(net), "steps": a.train_steps, "warmup": a.warmup,
        "batch": b, "steps_per_s": a.train_steps / secs,
        "samples_per_s": a.train_steps * b / secs, "ms_per_step": quantiles(ms),
        "loss_first": losses[0] if losses else None, "loss_last": losses[-1] if losses else None,
        "adamw": a.adamw, "lambda_cons": a.lambda_cons, "average_decay": a.average_decay}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    # (option, type, default, help); defaults = PolicyConfig::preset("low-dim")
    for opt, typ, default, hlp in [
        ("width", int, 128, "width W of the context and the action head"),
        ("heads", int, 4, "attention heads of the context and the head"),
        ("context-layers", int, 1, None), ("head-layers", int, 3, None),
        ("mlp-ratio", float, 2.0, "MLP hidden = round(W * ratio); also the text encoder's"),
        ("text-dim", int, 64, None), ("text-depth", int, 1, None), ("text-heads", int, 2, None),
        ("text-max-len", int, 96, None), ("horizon", int, 16, None), ("action-dim", int, 6, None),
        ("state-dim", int, 6, None),
        ("env-dim", int, 38, "chip-insertion's object state; 0 = no object-state token"),
        ("sigma-features", int, 32, None), ("ddim-steps", int, 10, "k of the DDIM sampler"),
        ("context-to-actions", int, 1, "1: add the pooled context to the action tokens"),
        ("modes", int, 1, "model.modes: candidate chunks (1: one chunk, the paper's)"),
        ("mode-relax", float, 0.05, "model.mode_relax"),
        ("mode-loss-weight", float, 0.1, "model.mode_loss_weight"),
        ("calls", int, 100, "timed calls per sampler"),
        ("warmup", int, 10, "untimed calls per sampler (training: untimed steps) first"),
        ("threads", int, 1, "torch.set_num_threads"),
        ("prompt", str, "Insert the chip into the slot of the PCB. Quality: High", None),
        # consistency (ConsistencyConfig)
        ("sigma-min", float, SIGMA_MIN, None), ("train-sigma-min", float, 2.0, None),
        ("sigma-max", float, SIGMA_MAX, None), ("rho", float, RHO, None),
        ("sigma-data", float, SIGMA_DATA, None), ("n-start", int, 2, None),
        ("n-end", int, 80, None), ("curriculum-steps", int, 1500, None),
        ("ema-decay", float, 0.95, "decay of the consistency target"),
        ("lambda-cons", float, 0.1, "weight of the consistency loss (0: L_act only)"),
        ("quality-dropout", float, 0.1, "probability of the Medium prompt"),
        # training (PolicyTrainConfig)
        ("train-steps", int, 0, "timed training steps (0: the inference benchmark)"),
        ("batch", int, 64, "samples per training step"),
        ("lr", float, 1e-3, "peak learning rate"), ("final-lr", float, 1e-5, None),
        ("lr-warmup-steps", int, 100, "linear learning-rate warm-up steps"),
        ("decay-steps", int, None, "step the cosine reaches final-lr (default: all steps)"),
        ("beta2", float, 0.95, None), ("weight-decay", float, 1e-4, None),
        ("grad-clip", float, 1.0, "maximum global gradient norm"),
        ("average-decay", float, 0.0, "decay of the deployed weight average (0: none)"),
        ("episode-len", int, 200, "frames per episode, for the pad mask of the chunks"),
        ("instruction", str, "Insert the chip into the slot of the PCB.",
         "training prompts: this + ' Quality: Low|Medium|High'"),
    ]:
        ap.add_argument("--" + opt, type=typ, default=default, help=hlp)
    ap.add_argument("--parameterization", choices=["preconditioned", "raw-x0"],
                    default="preconditioned")
    ap.add_argument("--adamw", choices=["default", "foreach", "fused"], default="default",
                    help="torch.optim.AdamW implementation (default: PyTorch's choice)")
    ap.add_argument("--pool-text", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--cache-prompt", action=argparse.BooleanOptionalAction, default=True,
                    help="encode the prompt once, as valuerl's Policy does")
    a = ap.parse_args()
    if a.sigma_features < 2 or a.sigma_features % 2:
        raise SystemExit("--sigma-features must be even and at least 2")
    if a.train_steps < 0 or a.n_start < 2 or a.n_end < a.n_start or a.batch < 1:
        raise SystemExit("need --train-steps >= 0, 2 <= --n-start <= --n-end, --batch >= 1")
    if a.decay_steps is None:
        a.decay_steps = a.warmup + a.train_steps
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)

    net = ConsistencyNet(a)
    params = count_params(net)
    print(f"pytorch consistency policy: {params} parameters, {a.threads} thread(s)",
          file=sys.stderr)
    for name, child in net.named_children():
        print(f"  {name:14s} {count_params(child):>9d}", file=sys.stderr)
    for name, p in net.named_parameters(recurse=False):
        print(f"  {name:14s} {p.numel():>9d}", file=sys.stderr)
    result = train(a, net) if a.train_steps > 0 else infer(a, net)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
