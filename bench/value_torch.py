#!/usr/bin/env python3
"""Reference throughput: valuerl's value estimator re-implemented in PyTorch.

The same architecture as `crates/valuerl-value/src/model.rs` (ValueEstimator::forward) with
the layers of `crates/valuerl-nn` and the training step of `crates/valuerl-value/src/train.rs`:

* SigLIP-style ViT: patch embedding as a Linear on flattened (c, ky, kx) patches, learned
  position embedding, pre-norm blocks (LN eps 1e-6, MHA with q/k/v/out projections, MLP with
  tanh-GELU), final LN; no class token;
* byte-level text encoder: vocab 259 (PAD 0, BOS 1, EOS 2, byte b -> 3 + b), learned position
  embedding, pre-norm blocks with the padding mask, final LN;
* Perceiver resampler (Full: learned queries, per layer q += xattn(ln_q(q), ln_kv(x)),
  q += mlp(ln_mlp(q)), final LN; Bare: one single-head cross-attention);
* value head: [history tokens, value query] through pre-norm cross blocks (self-attn,
  cross-attn to [views + view embedding, text], MLP), LN + Linear to the value bins; the
  text encoder runs once per distinct instruction row (as TextEncoder::forward_unique);
* loss: soft cross-entropy; AdamW (betas and weight decay of the config, eps 1e-8) with
  gradient-norm clipping.

Inputs are random tensors of the shapes valuerl's batches have: images [b, V, 3, S, S],
history [b, k, 3, S, S], the chip-insertion instruction byte-tokenized with BOS/EOS.

Measures training samples/s (batch 16 by default: 2 warm-up steps, then STEPS timed steps)
and annotation frames/s (batch 32, no_grad forward + softmax expectation, 1 warm-up pass,
then STEPS timed passes). Prints one JSON line:
{"train_samples_per_s", "infer_frames_per_s", "params", "threads", ...}.

Usage: python bench/value_torch.py [--preset short-history|tiny] [--steps N] [--threads N]
                                   [--model-json JSON] [--vit-only N]
`--model-json` (what `valuerl`'s benchmark passes) is the serialised Rust ModelConfig and
overrides the preset's built-in mirror of config.rs.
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

INSTRUCTION = "Insert the chip into the slot of the PCB."
VOCAB = 259


def default_model():
    """ModelConfig::default() of crates/valuerl-value/src/config.rs (serialised form)."""
    block = dict(dim=128, depth=2, heads=4, mlp_ratio=2.0, activation="GeluTanh")
    return {
        "cameras": ["scene", "wrist", "closeup"],
        "history_camera": "scene",
        "history": "stack:5",
        "vit": dict(image_size=64, patch=8, channels=3, **block),
        "text": dict(max_len=64, **block),
        "perceiver": dict(num_queries=8, dim=128, heads=4, depth=1, mlp_ratio=2.0,
                          activation="GeluTanh", variant="Full"),
        "head_depth": 2,
        "head_heads": 4,
        "bins": 256,
    }


def preset_model(name):
    """The `model` part of ValueConfig::preset(name)."""
    m = default_model()
    if name == "no-history":
        m["history"] = "none"
    elif name == "short-history":
        m["history"] = "stack:5"
    elif name == "long-history":
        m["history"] = "stack:30"
    elif name == "reference-code":
        m["history"] = "offset:5"
        m["perceiver"]["variant"] = "Bare"
    elif name == "tiny":
        d = 32
        m["vit"].update(patch=16, dim=d, depth=1, heads=2)
        m["text"].update(dim=d, depth=1, heads=2, max_len=48)
        m["perceiver"].update(dim=d, heads=2, num_queries=4)
        m["head_depth"] = 1
        m["head_heads"] = 2
        m["history"] = "offset:5"
    else:
        raise SystemExit(f"unknown preset {name!r}")
    return m


def history_len(h):
    if h == "none":
        return 0
    kind, k = h.split(":")
    return 1 if kind == "offset" else int(k)


def activation(name):
    if name == "GeluTanh":
        return lambda x: F.gelu(x, approximate="tanh")
    if name == "GeluErf":
        return F.gelu
    if name == "Relu":
        return F.relu
    raise SystemExit(f"unknown activation {name!r}")


def linear(i, o):
    # valuerl-nn Linear: Xavier-uniform weight, zero bias.
    lin = nn.Linear(i, o)
    nn.init.xavier_uniform_(lin.weight)
    nn.init.zeros_(lin.bias)
    return lin


def layer_norm(d):
    return nn.LayerNorm(d, eps=1e-6)


def normal_param(*shape):
    return nn.Parameter(torch.randn(*shape) * 0.02)


class MultiHeadAttention(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        assert dim % heads == 0
        self.heads, self.dim = heads, dim
        self.q_proj, self.k_proj = linear(dim, dim), linear(dim, dim)
        self.v_proj, self.out_proj = linear(dim, dim), linear(dim, dim)

    def split(self, x):
        b, t, _ = x.shape
        return x.view(b, t, self.heads, self.dim // self.heads).transpose(1, 2)

    def forward(self, q_in, kv_in, bias=None):
        """bias: additive [b, 1, 1, tk] (0 keep, -1e9 padding) or None."""
        b, tq, _ = q_in.shape
        q = self.split(self.q_proj(q_in))
        k = self.split(self.k_proj(kv_in))
        v = self.split(self.v_proj(kv_in))
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        return self.out_proj(o.transpose(1, 2).reshape(b, tq, self.dim))


class Mlp(nn.Module):
    def __init__(self, dim, hidden, act):
        super().__init__()
        self.fc1, self.fc2, self.act = linear(dim, hidden), linear(hidden, dim), activation(act)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class TransformerBlock(nn.Module):
    def __init__(self, dim, heads, hidden, act):
        super().__init__()
        self.layer_norm1, self.self_attn = layer_norm(dim), MultiHeadAttention(dim, heads)
        self.layer_norm2, self.mlp = layer_norm(dim), Mlp(dim, hidden, act)

    def forward(self, x, bias=None):
        h = self.layer_norm1(x)
        x = x + self.self_attn(h, h, bias)
        return x + self.mlp(self.layer_norm2(x))


class CrossBlock(nn.Module):
    def __init__(self, dim, heads, hidden, act):
        super().__init__()
        self.layer_norm1, self.self_attn = layer_norm(dim), MultiHeadAttention(dim, heads)
        self.layer_norm_cross, self.cross_attn = layer_norm(dim), MultiHeadAttention(dim, heads)
        self.layer_norm2, self.mlp = layer_norm(dim), Mlp(dim, hidden, act)

    def forward(self, x, context, context_bias=None):
        h = self.layer_norm1(x)
        x = x + self.self_attn(h, h)
        x = x + self.cross_attn(self.layer_norm_cross(x), context, context_bias)
        return x + self.mlp(self.layer_norm2(x))


def mlp_hidden(c):
    return int(round(c["dim"] * c["mlp_ratio"]))


class VisionEncoder(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.patch, d = c["patch"], c["dim"]
        n = (c["image_size"] // c["patch"]) ** 2
        self.patch_embedding = linear(c["channels"] * c["patch"] ** 2, d)
        self.position_embedding = normal_param(n, d)
        self.layers = nn.ModuleList(
            TransformerBlock(d, c["heads"], mlp_hidden(c), c["activation"]) for _ in range(c["depth"]))
        self.post_layernorm = layer_norm(d)

    def forward(self, images):
        b, c, h, w = images.shape
        p = self.patch
        x = images.reshape(b, c, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5)
        x = x.reshape(b, (h // p) * (w // p), c * p * p)
        x = self.patch_embedding(x) + self.position_embedding
        for layer in self.layers:
            x = layer(x)
        return self.post_layernorm(x)


class TextEncoder(nn.Module):
    def __init__(self, c):
        super().__init__()
        d = c["dim"]
        self.max_len = c["max_len"]
        self.token_embedding = nn.Embedding(VOCAB, d)
        nn.init.normal_(self.token_embedding.weight, std=0.02)
        self.position_embedding = normal_param(c["max_len"], d)
        self.layers = nn.ModuleList(
            TransformerBlock(d, c["heads"], mlp_hidden(c), c["activation"]) for _ in range(c["depth"]))
        self.final_layer_norm = layer_norm(d)

    def tokenize(self, texts):
        keep = max(self.max_len, 2) - 2
        seqs = [[1] + [3 + b for b in t.encode("utf-8")[:keep]] + [2] for t in texts]
        t = max(len(s) for s in seqs)
        ids = torch.tensor([s + [0] * (t - len(s)) for s in seqs], dtype=torch.long)
        mask = torch.tensor([[1.0] * len(s) + [0.0] * (t - len(s)) for s in seqs])
        return ids, mask

    def forward(self, ids, bias):
        x = self.token_embedding(ids) + self.position_embedding[: ids.shape[1]]
        for layer in self.layers:
            x = layer(x, bias)
        return self.final_layer_norm(x)


class PerceiverLayer(nn.Module):
    def __init__(self, c):
        super().__init__()
        d = c["dim"]
        self.ln_q, self.ln_kv = layer_norm(d), layer_norm(d)
        self.cross_attn = MultiHeadAttention(d, c["heads"])
        self.ln_mlp, self.mlp = layer_norm(d), Mlp(d, mlp_hidden(c), c["activation"])


class PerceiverResampler(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.queries = normal_param(c["num_queries"], c["dim"])
        self.bare = c["variant"] == "Bare"
        if self.bare:
            self.cross_attn = MultiHeadAttention(c["dim"], 1)
        else:
            self.layers = nn.ModuleList(PerceiverLayer(c) for _ in range(c["depth"]))
            self.final_layer_norm = layer_norm(c["dim"])

    def forward(self, x):
        q = self.queries.unsqueeze(0).expand(x.shape[0], -1, -1)
        if self.bare:
            return self.cross_attn(q, x)
        for l in self.layers:
            q = q + l.cross_attn(l.ln_q(q), l.ln_kv(x))
            q = q + l.mlp(l.ln_mlp(q))
        return self.final_layer_norm(q)


def mask_to_bias(mask):
    b, t = mask.shape
    return ((mask - 1.0) * 1e9).view(b, 1, 1, t)


class ValueEstimator(nn.Module):
    def __init__(self, m):
        super().__init__()
        d = m["vit"]["dim"]
        self.n_views = len(m["cameras"])
        self.k = history_len(m["history"])
        self.vision = VisionEncoder(m["vit"])
        self.text = TextEncoder(m["text"])
        self.view_embedding = normal_param(max(self.n_views, 1), 1, d)
        if self.k > 0:
            self.history_time_embedding = normal_param(self.k, 1, d)
            self.perceiver = PerceiverResampler(m["perceiver"])
        self.value_query = normal_param(1, 1, d)
        hidden = max(int(round(d * m["vit"]["mlp_ratio"])), 1)
        self.head = nn.ModuleList(
            CrossBlock(d, m["head_heads"], hidden, m["vit"]["activation"]) for _ in range(m["head_depth"]))
        self.head_norm = layer_norm(d)
        self.head_out = linear(d, m["bins"])
        self.dim = d

    def forward(self, images, history, text_ids, text_mask):
        b, v, c, h, w = images.shape
        d = self.dim
        vis = self.vision(images.reshape(b * v, c, h, w))
        p = vis.shape[1]
        vis = (vis.view(b, v, p, d) + self.view_embedding.unsqueeze(0)).reshape(b, v * p, d)
        # One encoding per distinct instruction row, gathered back (as valuerl's
        # TextEncoder::forward_unique; every frame of an episode repeats the instruction).
        rows = torch.cat([text_ids.to(torch.float32), text_mask], 1)
        _, inverse = torch.unique(rows, dim=0, return_inverse=True)
        first = torch.zeros(int(inverse.max()) + 1, dtype=torch.long).scatter_(
            0, inverse, torch.arange(b))
        txt = self.text(text_ids[first], mask_to_bias(text_mask[first]))[inverse]
        context = torch.cat([vis, txt], 1)
        context_mask = torch.cat([torch.ones(b, v * p, dtype=text_mask.dtype), text_mask], 1)
        query = self.value_query.expand(b, 1, d)
        if self.k > 0:
            k = history.shape[1]
            hv = self.vision(history.reshape(b * k, c, h, w))
            hv = (hv.view(b, k, p, d) + self.history_time_embedding.unsqueeze(0)).reshape(b, k * p, d)
            suffix = torch.cat([self.perceiver(hv), query], 1)
        else:
            suffix = query
        cbias = mask_to_bias(context_mask)
        for block in self.head:
            suffix = block(suffix, context, cbias)
        return self.head_out(self.head_norm(suffix[:, -1]))


def soft_cross_entropy(logits, targets):
    return -(targets * F.log_softmax(logits, -1)).sum(-1).mean()


def decode(logits):
    p = logits.softmax(-1)
    centers = torch.linspace(0.0, 1.0, p.shape[-1])
    return (p * centers).sum(-1).tolist()


def inputs(model, m, b, gen):
    s = m["vit"]["image_size"]
    images = torch.rand(b, model.n_views, 3, s, s, generator=gen) * 2 - 1
    history = torch.rand(b, model.k, 3, s, s, generator=gen) * 2 - 1 if model.k > 0 else None
    ids, mask = model.text.tokenize([INSTRUCTION] * b)
    return images, history, ids, mask


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="short-history")
    ap.add_argument("--model-json", default=None)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--infer-batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--beta1", type=float, default=0.9)
    ap.add_argument("--beta2", type=float, default=0.95)
    ap.add_argument("--weight-decay", type=float, default=0.1)
    ap.add_argument("--grad-clip", type=float, default=3.0)
    ap.add_argument("--vit-only", type=int, default=0, metavar="N",
                    help="only time the vision encoder's no-grad forward on N random images "
                         "(compare `cargo run --release -p valuerl-nn --example vit_profile` "
                         "with VIT_BATCH=N) and print {vit_infer_ms}")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    m = json.loads(a.model_json) if a.model_json else preset_model(a.preset)
    if not m.get("cameras"):
        m["cameras"] = ["scene", "wrist", "closeup"]
    model = ValueEstimator(m)
    if a.vit_only > 0:
        s = m["vit"]["image_size"]
        imgs = torch.rand(a.vit_only, 3, s, s, generator=torch.Generator().manual_seed(2)) * 2 - 1
        model.eval()
        with torch.no_grad():
            model.vision(imgs)
            t0 = time.perf_counter()
            for _ in range(a.steps):
                model.vision(imgs)
            ms = (time.perf_counter() - t0) / a.steps * 1e3
        print(json.dumps({"vit_infer_ms": ms, "images": a.vit_only, "threads": a.threads,
                          "torch": torch.__version__}))
        return
    params = sum(p.numel() for p in model.parameters())
    print(f"pytorch value estimator ({a.preset}): {params} parameters, {a.threads} threads",
          file=sys.stderr)
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr, betas=(a.beta1, a.beta2), eps=1e-8,
                            weight_decay=a.weight_decay)
    gen = torch.Generator().manual_seed(1)
    x = inputs(model, m, a.batch, gen)
    targets = torch.rand(a.batch, m["bins"], generator=gen)
    targets = targets / targets.sum(-1, keepdim=True)

    def train_step():
        opt.zero_grad(set_to_none=True)
        loss = soft_cross_entropy(model(*x), targets)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), a.grad_clip)
        opt.step()
        return loss.item()

    model.train()
    for _ in range(2):
        train_step()
    t0 = time.perf_counter()
    for _ in range(a.steps):
        loss = train_step()
    train_s = time.perf_counter() - t0
    if not math.isfinite(loss):
        raise SystemExit(f"training loss became {loss}")

    model.eval()
    xi = inputs(model, m, a.infer_batch, gen)
    with torch.no_grad():
        decode(model(*xi))
        t0 = time.perf_counter()
        for _ in range(a.steps):
            vals = decode(model(*xi))
        infer_s = time.perf_counter() - t0
    assert len(vals) == a.infer_batch
    print(json.dumps({
        "train_samples_per_s": a.steps * a.batch / train_s,
        "infer_frames_per_s": a.steps * a.infer_batch / infer_s,
        "params": params,
        "threads": a.threads,
        "torch": torch.__version__,
        "preset": a.preset,
        "steps": a.steps,
        "train_batch": a.batch,
        "infer_batch": a.infer_batch,
    }))


if __name__ == "__main__":
    main()
