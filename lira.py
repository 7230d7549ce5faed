"""LIRA: Local cross-layer Information Routing for vision-language-Action decoding.

The paper's method first, whole, in its order (Sec. 3.1; Sec. 3.2, Eq. 1-2; Sec. 3.3, Eq. 3),
then the policy; after them, apart, the generic parts (attention, MLP, the VLM stand-in), the
checkpoints and the report of ``python lira.py``.

  camera images + instruction words      M learnable LIRA Query tokens (LiraQuery)
      VLM input [task tokens (N); queries (M)]  ->  VLM layers 0 .. L-1
                                |  split each layer's hidden state (split_features)
          T^(l) (B, N, D): task tokens      R^(l) (B, M, D): LIRA Queries, every layer l
                 |     route_window (Eq. 1): R~^(i) = [R^(l) : |l - i| <= r], clipped, (B, W*M, D)
                 v                             v            proprio -> phi_p -> E^p (B, 1, D)
  X^(0) -> PFB 0 -> PFB 1 -> ... -> PFB L-1 -> LayerNorm, Linear -> chunk a^ (B, H, A)
           PFB i (Eq. 2): Bridge Attention of X to X, [R~^(i); E^p] and T^(i); an FFN
                                   Eq. 3: L1 between a^ and the expert's chunk a

Symbols (used in every shape comment):
    B  batch                     L  VLM layers (= number of PFBs)
    M  LIRA Query tokens         N  task tokens (image patches + keypoints + words)
    H  action chunk length       A  action dim          P  proprio dim
    D  VLM width                 d  decoder width       W  routed layers |W_r(i)|
    S  sequence length (tokens)  px image side          C  a width     K  keypoints per camera
    heads, hs  attention heads, head size               grid  patches per image side

Tiny preset (L = 4, M = 8, D = 64): R (B, 4, 8, 64) -> PFB 1 reads layers [0, 1, 2] -> R~^(1)
(B, 24, 64). LIRA's routing differs from VLA-Adapter's in one line, ActionDecoder.forward's
route_window call (one-to-one's r = 0 returns layer i's M queries alone).

Layers are 1..L in the paper, 0..L-1 here: PFB i reads layer i, HF's ``hidden_states[i + 1]``
(0: the embeddings). route_window, gather_queries, l1_chunk_loss need torch alone: paste them."""

from __future__ import annotations

import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

# --- Configuration: the routings as data, one dataclass, two presets -------------------------
# PFB i's window, the (centre, r) of route_window, given L and cfg.radius (Table 7's widths,
# Table 5's query-budget control). Even widths put the extra layer deeper.
ROUTINGS = {
    "one-to-one": lambda i, L, r: (i, 0),  # VLA-Adapter: the matched layer only
    "lira": lambda i, L, r: (i, r),  # Eq. 1: {l : |l - i| <= r}
    "two-layer": lambda i, L, r: (i, (0, 1)),  # {i, i+1}
    "four-layer": lambda i, L, r: (i, (1, 2)),  # {i-1, ..., i+2}
    "global": lambda i, L, r: (i, L - 1),  # every layer feeds every PFB
    "last-layer": lambda i, L, r: (L - 1, 0),  # every PFB reads the last layer's M queries
}
BRIDGE_FORMS = ("separate", "joint")  # see BridgeAttention
FILM_WORDS = ("mean", "attention")  # see TinyVLM.word_summary
ZERO_OK = ("radius", "keypoints")  # int fields that may be 0


def _opt(default, help: str, choices=None):  # a field, its --help line, the values it takes
    return field(default=default, metadata={"help": help, "choices": choices})


@dataclass
class LiraConfig:
    """The model. Class defaults are the tiny preset; paper_sized() gives the paper's sizes."""
    # --- observations: two cameras (agentview, wrist), the instruction, proprio ---------------
    image_size: int = _opt(64, "camera image side in pixels (both cameras, square)")
    patch_size: int = _opt(32, "pixels per patch side: (image_size / patch_size)^2 patches each")
    stem_channels: tuple = _opt((16, 32), "channels of the stride-2 conv stem; none = ViT patchify")
    keypoints: int = _opt(16, "spatial-softmax keypoint tokens per camera (0 = none)")
    max_words: int = _opt(12, "instruction tokens, padded (sim's longest instruction has 12)")
    proprio_dim: int = _opt(4, "P, proprio dim (sim.PROPRIO_DIM)")
    # --- the VLM ------------------------------------------------------------------------------
    width: int = _opt(64, "D, VLM width")
    layers: int = _opt(4, "L, VLM layers = Parallel Fusion Blocks")
    heads: int = _opt(4, "VLM attention heads")
    mlp_hidden: int = _opt(128, "VLM MLP hidden width")
    queries: int = _opt(8, "M, LIRA Query tokens")
    # --- the action decoder and its routing (Sec. 3.2) ----------------------------------------
    chunk: int = _opt(8, "H, actions predicted per call")
    action_dim: int = _opt(4, "A, action dim (sim.ACTION_DIM)")
    decoder_width: int = _opt(64, "d, decoder width")
    decoder_heads: int = _opt(4, "decoder attention heads")
    decoder_mlp_hidden: int = _opt(128, "decoder FFN hidden width")
    routing: str = _opt("lira", "the layers each PFB reads", tuple(ROUTINGS))
    radius: int = _opt(1, "r of Eq. 1 (routing lira only)")
    bridge: str = _opt("separate", "Bridge Attention: separate softmaxes or one joint softmax",
                       BRIDGE_FORMS)
    # --- the VLM stand-in's early fusion of the words (ours, not the paper's) ----------------
    film: bool = _opt(True, "the instruction modulates the conv stem (FiLM); needs a stem")
    film_words: str = _opt("mean", "what FiLM reads of the words: their mean, or an attention-"
                           "pooled sum that can tell their order", FILM_WORDS)
    words_first: bool = _opt(True, "VLM input [words; cameras; queries], not [cameras; words; ...]")

    def __post_init__(self):  # each message names the field and what to change
        c = self.stem_channels
        if not isinstance(c, (tuple, list)) or any(type(k) is not int or k < 1 for k in c):
            raise ValueError(f"stem_channels={c!r}: expected positive integers, e.g. (16, 32)")
        self.stem_channels = c = tuple(c)
        for f in fields(self):
            v, allowed = getattr(self, f.name), f.metadata["choices"]
            lo = int(f.name not in ZERO_OK)
            if allowed and v not in allowed:
                raise ValueError(f"{f.name}={v!r}: expected one of {', '.join(allowed)}")
            if f.type == "int" and (type(v) is not int or v < lo):
                raise ValueError(f"{f.name}={v!r}: expected an integer >= {lo}")
        if self.image_size % self.patch_size or self.patch_size % 2 ** len(c):
            raise ValueError(f"patch_size={self.patch_size}: expected a divisor of image_size="
                             f"{self.image_size}, a multiple of the stem's downsampling 2^{len(c)}")
        for w, h in (("width", "heads"), ("decoder_width", "decoder_heads")):
            if getattr(self, w) % getattr(self, h):
                raise ValueError(f"{h}={getattr(self, h)}: expected a divisor of {w}")
        if (self.film or self.keypoints) and not c:
            raise ValueError("stem_channels=none: expected channels (film and keypoints act on the "
                             "conv stem), or film=false and keypoints=0")

    @classmethod
    def tiny(cls, **overrides) -> LiraConfig:
        """Trains on a laptop CPU in minutes: 64 px, D=64, L=4, M=8, FiLM and words first."""
        return cls(**overrides)

    @classmethod
    def paper_sized(cls, **overrides) -> LiraConfig:
        """M=64, r=1 (Sec. 4.1); Qwen2.5-0.5B's D, L, heads, MLP width; VLA-Adapter's H, A, P, 224
        px in 14 px patches, 8 decoder heads; ours d, FFN, 32 words (docs/vla-adapter.md). VLM
        layers of 286.6 M parameters, not Qwen's 357.9 M: a GELU MLP (-4.4 M a layer against
        SwiGLU), full multi-head k, v (+1.4 M a layer against Qwen's 2 of 14 heads)."""
        sizes = dict(image_size=224, patch_size=14, stem_channels=(), keypoints=0, film=False,
                     words_first=False, max_words=32, width=896, layers=24, heads=14, queries=64,
                     mlp_hidden=4864, chunk=8, action_dim=7, proprio_dim=8, decoder_width=512,
                     decoder_heads=8, decoder_mlp_hidden=2048)
        return cls(**{**sizes, **overrides})

    grid = property(lambda self: self.image_size // self.patch_size)  # patches per image side
    n_task = property(lambda self: 2 * (self.grid ** 2 + self.keypoints) + self.max_words)  # N


# --- Sec. 3.1: the depth-aligned interface: LIRA Query tokens, T^(l) and R^(l) ----------------
class LiraQuery(nn.Module):
    """M learnable LIRA Query tokens appended to the VLM input (Sec. 3.1). train.py's default
    keeps pretrain.py's frozen; --lira-queries tuned or fresh trains them by Eq. 3, as the paper."""
    def __init__(self, cfg: LiraConfig):
        super().__init__()
        self.tokens = nn.Parameter(torch.randn(cfg.queries, cfg.width) * 0.02)

    def forward(self, B: int):
        return self.tokens.expand(B, -1, -1)  # (B, M, D)


def split_features(hidden_state: torch.Tensor, M: int):
    """One layer's hidden state (B, N+M, D) -> task-token features T (B, N, D) and LIRA Query
    features R (B, M, D). TinyVLM puts the M queries last; with an HF VLM use gather_queries."""
    if isinstance(M, bool) or not isinstance(M, int) or not 0 < M < hidden_state.shape[1]:
        raise ValueError(f"M={M!r}: expected an integer in [1, {hidden_state.shape[1] - 1}] "
                         f"(the query tokens of a (B, N+M, D) hidden state)")
    return hidden_state[:, :-M], hidden_state[:, -M:]


def gather_queries(hidden_states, query_mask: torch.Tensor) -> torch.Tensor:
    """HF hidden states -> the LIRA Query features R (B, L, M, D) that route_window takes.
    hidden_states: the L+1 tensors (B, S, D) of ``output_hidden_states=True``; index 0, the
    embeddings, is dropped: R[:, l] is VLM layer l. query_mask: bool (B, S), True at each sample's
    M query positions. Select by mask, not ``h[:, -M:]``: right padding or a stop token shifts
    the queries. Qwen2 and Llama return hidden_states[-1] after the final norm, as VLA-Adapter."""
    hs = tuple(hidden_states)[1:]  # drop the embedding output
    if not hs or any(h.dim() != 3 or h.shape != hs[0].shape for h in hs):
        raise ValueError("hidden_states: expected L+1 >= 2 tensors of one (B, S, D) shape")
    B, S, _ = hs[0].shape
    if query_mask.dtype != torch.bool or tuple(query_mask.shape) != (B, S):
        raise ValueError(f"query_mask: expected bool ({B}, {S}), got {query_mask.dtype} "
                         f"{tuple(query_mask.shape)}")
    counts = query_mask.sum(dim=1)  # (B,)
    M = int(counts[0])
    if M == 0 or bool((counts != M).any()):
        raise ValueError(f"query_mask: expected the same number M > 0 of query positions in "
                         f"every sample, got {counts.tolist()}")
    pos = query_mask.nonzero()[:, 1].view(B, M)  # (B, M): each sample's query positions, ascending
    rows = torch.arange(B, device=pos.device)[:, None]  # (B, 1)
    return torch.stack([h[rows, pos] for h in hs], dim=1)  # (B, L, M, D)


# --- Sec. 3.2, Eq. 1: the routing window (route_window is copyable: torch only) ---------------
def route_window(layers, i, r=1):
    """Eq. 1: the LIRA Query features of the layers {l : |l - i| <= r}, clipped to [0, L-1],
    concatenated on the token axis in ascending layer order.

    layers: stacked (B, L, M, D), or a sequence of L tensors (B, M, D); entry l is VLM layer l
            (0-based: from HF hidden states, drop the embedding output at index 0 first).
    i:      0-based PFB index, any integer-like value (e.g. numpy.int64).
    r:      radius, an integer >= 0 (0 = VLA-Adapter's one-to-one), or (before, after).
    returns (B, W*M, D), W = |W_r(i)|: 3M inside, 2M at the ends for r = 1. A stacked,
    contiguous input gives a view (no copy). The order of the routed layers matters only to a
    head that gives its keys positions (RoPE, learned position embeddings); attention without
    positions, as in BridgeAttention, gives the same output for any order.
    """
    import operator

    def index(v, name, lo=0, hi=None):  # integer-like only: bool, float and None are refused
        try:
            n = None if isinstance(v, (bool, float)) else operator.index(v)
        except TypeError:
            n = None
        if n is None or n < lo or (hi is not None and n >= hi):
            raise ValueError(f"{name}={v!r}: expected an integer in [{lo}, {hi or 'inf'})")
        return n

    pair = isinstance(r, (tuple, list)) and len(r) == 2
    before, after = (index(r[0], "r[0]"), index(r[1], "r[1]")) if pair else (index(r, "r"),) * 2
    if not isinstance(layers, torch.Tensor):
        layers = list(layers)
        if not layers or any(not isinstance(t, torch.Tensor) or t.dim() != 3
                             or t.shape != layers[0].shape for t in layers):
            raise ValueError("layers: expected (B, L, M, D) or L tensors of one (B, M, D) shape")
    elif layers.dim() != 4:
        raise ValueError(f"layers: expected (B, L, M, D), got shape {tuple(layers.shape)}")
    L = len(layers) if isinstance(layers, list) else layers.shape[1]
    i = index(i, "i", 0, L)
    lo, hi = max(0, i - before), min(L - 1, i + after)  # the clipped window [lo, hi]
    if isinstance(layers, list):
        return torch.cat(layers[lo:hi + 1], dim=1)  # (B, W*M, D)
    B, _, M, D = layers.shape
    return layers[:, lo:hi + 1].reshape(B, (hi - lo + 1) * M, D)  # (B, W, M, D) -> (B, W*M, D)


def routing_windows(cfg: LiraConfig) -> list:
    """Per PFB i, the (centre, r) such that route_window(R, centre, r) is its R~^(i)."""
    return [ROUTINGS[cfg.routing](i, cfg.layers, cfg.radius) for i in range(cfg.layers)]


# --- Sec. 3.2, Eq. 2: Bridge Attention, the Parallel Fusion Blocks, the decoder ---------------
class BridgeAttention(nn.Module):
    """Action Queries X attend to themselves, to [R~^(i); E^p], and to T^(i) behind tanh(g).
    The paper names self- and cross-attention only (Sec. 3.1); the three key sets and the gate
    g (0 at init) are VLA-Adapter's. cfg.bridge picks the form, with the same parameters:
    "separate" (default, ours): y = W_o[attn(X,X) + attn(X,[R~;E^p]) + tanh(g) attn(X,T)]: the
        gate shuts T out at init, and a wider window dilutes E^p only, not X or T.
    "joint" (VLA-Adapter's code): one softmax over [X; R~; E^p; T], tanh(g) scaling T's logits:
        every key set competes. Ours in both: padded words masked, a LayerNorm per input."""
    def __init__(self, cfg: LiraConfig):
        super().__init__()
        d, D = cfg.decoder_width, cfg.width
        self.heads, self.form = cfg.decoder_heads, cfg.bridge
        self.q, self.kv_self = nn.Linear(d, d), nn.Linear(d, 2 * d)  # kv_*: (k, v) of a key set
        self.kv_query, self.kv_task = nn.Linear(D, 2 * d), nn.Linear(D, 2 * d)
        self.ln_query, self.ln_task = nn.LayerNorm(D), nn.LayerNorm(D)
        self.gate = nn.Parameter(torch.zeros(1))  # g
        self.proj = nn.Linear(d, d)

    def keys(self, x, task, cond):
        """q (B, heads, H, hs), then the (k, v) of X, of [R~; E^p] and of T, (B, heads, S, hs)."""
        kv = (self.kv_self(x), self.kv_query(self.ln_query(cond)), self.kv_task(self.ln_task(task)))
        return split_heads(self.q(x), self.heads), [
            tuple(split_heads(t, self.heads) for t in y.chunk(2, dim=-1)) for y in kv]

    def forward(self, x, task, cond, task_valid):
        # x (B, H, d); task T^(i) (B, N, D); cond [R~^(i); E^p] (B, W*M+1, D); task_valid (B, N)
        B, H, d = x.shape
        q, ((k_s, v_s), (k_c, v_c), (k_t, v_t)) = self.keys(x, task, cond)
        task_mask, gate = task_valid[:, None, None, :], torch.tanh(self.gate)  # (B, 1, 1, N)
        if self.form == "separate":
            y = attention(q, k_s, v_s) + attention(q, k_c, v_c) + gate * attention(
                q, k_t, v_t, task_mask)  # (B, heads, H, hs)
        else:  # joint: scaling the task keys by tanh(g) scales their logits q.k by tanh(g)
            k = torch.cat([k_s, k_c, gate * k_t], 2)  # (B, heads, S, hs), S = H + W*M+1 + N
            mask = F.pad(task_mask, (H + k_c.shape[2], 0), value=True)  # (B, 1, 1, S)
            y = attention(q, k, torch.cat([v_s, v_c, v_t], 2), mask)  # (B, heads, H, hs)
        return self.proj(y.transpose(1, 2).reshape(B, H, d))  # (B, H, d)


class ParallelFusionBlock(nn.Module):
    """Eq. 2: X^(i) = PFB_i(X^(i-1); T^(i), R~^(i), E^p): Bridge Attention, then an FFN."""
    def __init__(self, cfg: LiraConfig):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(cfg.decoder_width), nn.LayerNorm(cfg.decoder_width)
        self.bridge, self.ffn = BridgeAttention(cfg), MLP(cfg.decoder_width, cfg.decoder_mlp_hidden)

    def forward(self, x, task, cond, task_valid):
        x = x + self.bridge(self.ln1(x), task, cond, task_valid)
        return x + self.ffn(self.ln2(x))


class ActionDecoder(nn.Module):
    """Action Queries X^(0) -> L PFBs (Eq. 2) -> a LayerNorm and a linear head (Sec. 3.3) ->
    (B, H, A). windows: per PFB the (centre, r) of its route_window; T^(i) stays depth-aligned.
    X^(0) has a learned row per chunk step (ours; VLA-Adapter's starts from H equal rows)."""
    def __init__(self, cfg: LiraConfig, windows: Sequence):
        super().__init__()
        self.windows = list(windows)
        self.action_queries = nn.Parameter(torch.randn(cfg.chunk, cfg.decoder_width) * 0.02)
        self.proprio = nn.Linear(cfg.proprio_dim, cfg.width)  # phi_p
        self.blocks = nn.ModuleList(ParallelFusionBlock(cfg) for _ in self.windows)
        self.ln_out = nn.LayerNorm(cfg.decoder_width)
        self.head = nn.Linear(cfg.decoder_width, cfg.action_dim)

    def forward(self, task_feats, query_feats, proprio, task_valid):
        # task_feats: L tensors (B, N, D); query_feats: (B, L, M, D); proprio: (B, P), normalised
        e_p = self.proprio(proprio)[:, None]  # (B, 1, D)
        x = self.action_queries.expand(proprio.shape[0], -1, -1)  # (B, H, d)
        for i, (block, (centre, r)) in enumerate(zip(self.blocks, self.windows)):
            routed = route_window(query_feats, centre, r)  # (B, W*M, D): Eq. 1, LIRA's line
            cond = torch.cat([routed, e_p], dim=1)  # (B, W*M+1, D)
            x = block(x, task_feats[i], cond, task_valid)  # Eq. 2
        return self.head(self.ln_out(x))  # (B, H, d) -> (B, H, A)


# --- Sec. 3.3, Eq. 3: the L1 chunk loss (copyable: torch only) --------------------------------
def l1_chunk_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 3: E_D[(1/H) sum_h ||a^_{t+h} - a_{t+h}||_1], pred, target (B, H, A): the L1 norm sums
    over A, the mean runs over H and the batch. F.l1_loss (VLA-Adapter's finetune.py) also
    averages over A: the same minimiser, a loss A times smaller."""
    if pred.shape != target.shape or pred.dim() != 3:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)}: expected "
                         f"two (B, H, A) tensors of one shape")
    if pred.numel() == 0:
        raise ValueError(f"pred {tuple(pred.shape)}: empty batch, the mean of Eq. 3 is undefined")
    return (pred - target).abs().sum(dim=-1).mean()


# --- The policy: VLM + decoder, normalisation, Eq. 3, step-wise inference ---------------------
class LiraPolicy(nn.Module):
    """TinyVLM + ActionDecoder, normalisation statistics as buffers. batch: "agentview", "wrist"
    uint8 (B, px, px, 3); "proprio" (B, P); "words" (B, max_words) or "instruction" (B str); to
    train, "actions" (B, H, A), z-scored with proprio by the training data's statistics (ours;
    VLA-Adapter maps q01, q99 to -1, 1). Step-wise as in LeRobot: reset(), select_action(obs)."""
    n_action_steps = 4  # actions executed from each chunk before planning again; load() sets it

    def __init__(self, cfg: LiraConfig):
        super().__init__()
        self.cfg = cfg
        self.vlm, self.decoder = TinyVLM(cfg), ActionDecoder(cfg, routing_windows(cfg))
        for name, dim in (("action", cfg.action_dim), ("proprio", cfg.proprio_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))
        self.apply(init_weights)
        for film in [c.film for c in self.vlm.cameras if c.film is not None]:
            nn.init.zeros_(film.weight), nn.init.zeros_(film.bias)  # FiLM starts as the identity
        self._queues = None  # select_actions' plans, one list per environment (reset)

    def set_normalization(self, actions, proprio):
        """mean/std from training data: actions (..., A), proprio (..., P); std clamped at 1e-2."""
        for name, x in (("action", actions), ("proprio", proprio)):
            mean, std = getattr(self, f"{name}_mean"), getattr(self, f"{name}_std")
            x = torch.as_tensor(x, dtype=torch.float32).reshape(-1, mean.numel())  # (n, dim)
            mean[:], std[:] = x.mean(0), x.std(0).clamp(min=1e-2)

    def features(self, batch):
        """The VLM's T^(l) (L tensors (B, N, D)), R (B, L, M, D), task mask (B, N), keypoints."""
        words = batch["words"] if "words" in batch else tokenize(batch["instruction"],
                                                                  self.cfg.max_words)
        hidden, task_valid, keypoints = self.vlm([batch["agentview"], batch["wrist"]],
                                                 words.to(self.action_mean.device))
        split = [split_features(h, self.cfg.queries) for h in hidden[1:]]  # drop embeddings
        query_feats = torch.stack([r for _, r in split], dim=1)  # (B, L, M, D)
        return [t for t, _ in split], query_feats, task_valid, keypoints

    def chunk(self, batch):
        """The normalised chunk (B, H, A). train.py's cache gives "task_hidden" (B, L+1, N, D),
        the task tokens entering each layer and leaving the last, "task_valid", and R as
        "query_feats" (B, L, M, D) if the queries are frozen, else query_features computes R."""
        if "task_hidden" in batch:
            hidden, valid = batch["task_hidden"], batch["task_valid"]  # (B, L+1, N, D), (B, N)
            R = batch["query_feats"] if "query_feats" in batch else self.vlm.query_features(
                hidden[:, :-1], valid)  # (B, L, M, D)
            task_feats = hidden[:, 1:].unbind(1)  # T^(l), l = 0..L-1: the states leaving layer l
        else:
            task_feats, R, valid, _ = self.features(batch)
        proprio = (batch["proprio"] - self.proprio_mean) / self.proprio_std  # (B, P)
        return self.decoder(task_feats, R, proprio, valid)  # (B, H, A)

    def forward(self, batch):
        """Training: (loss, info), loss = Eq. 3 on the z-scored chunk."""
        target = (batch["actions"] - self.action_mean) / self.action_std  # (B, H, A)
        loss = l1_chunk_loss(self.chunk(batch), target)
        return loss, {"loss": loss.item()}

    @torch.no_grad()
    def predict_chunk(self, obs) -> torch.Tensor:
        """Inference: a batch (see above) -> actions (B, H, A) in raw units."""
        return self.chunk(obs) * self.action_std + self.action_mean

    def reset(self, n: int = 1):
        """At the start of an episode (of n environments stepped in lockstep): drop the plans."""
        self._queues = [[] for _ in range(n)]

    @torch.no_grad()
    def select_actions(self, observations: Sequence[dict], slots: Sequence[int] | None = None):
        """One action per observation, float32 (n, A) in the env's units. Slot j of the last
        reset(n) keeps a queue; one forward plans every empty one: n_action_steps of its chunk."""
        slots, queues = list(range(len(observations)) if slots is None else slots), self._queues
        if queues is None or len(slots) != len(observations) or not all(
                0 <= j < len(queues) for j in slots):
            raise ValueError(f"slots {slots} for {len(observations)} observations: expected one "
                             f"each, below the last reset(n)'s n ({queues and len(queues)})")
        if need := [k for k, j in enumerate(slots) if not queues[j]]:
            batch = observation_batch([observations[k] for k in need], self.action_mean.device)
            for k, chunk in zip(need, self.predict_chunk(batch).cpu().numpy()):  # (H, A) each
                queues[slots[k]] = list(chunk[:self.n_action_steps])
        return np.stack([queues[j].pop(0) for j in slots]).astype(np.float32)  # (n, A)

    def select_action(self, observation: dict):
        """One env observation dict -> one action (A,). Call reset() at each episode's start."""
        if self._queues is None:
            self.reset()
        return self.select_actions([observation])[0]

    @classmethod
    def load(cls, path: str, cfg: LiraConfig | None = None) -> LiraPolicy:
        """A checkpoint's policy in eval mode, torch alone (no sim); a cfg given refuses others."""
        return load_checkpoint(path, cfg)[0]


def observation_batch(observations: Sequence[dict], device="cpu") -> dict:
    """Env observations (dicts of numpy arrays and an instruction) as one batch."""
    batch = {k: torch.from_numpy(np.stack([o[k] for o in observations])).to(device)
             for k in ("agentview", "wrist", "proprio")}  # (B, px, px, 3) uint8 each; (B, P)
    return {**batch, "instruction": [o["instruction"] for o in observations]}


# ==== Generic parts, not the paper's method: attention, MLP, init, the VLM stand-in ===========
# The paper's VLM (Prismatic-style, on Qwen2.5-0.5B) cannot be downloaded here: TinyVLM has its
# interface (tokens in, L+1 hidden states out, as in HF); pretrain.py teaches it where things are.
def attention(q, k, v, mask=None):
    """q (B, heads, S_q, hs), k and v (B, heads, S_k, hs), bool mask (True: attend)."""
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)


def split_heads(t: torch.Tensor, heads: int) -> torch.Tensor:
    return t.view(*t.shape[:2], heads, -1).transpose(1, 2)  # (B, S, C) -> (B, heads, S, hs)


class MLP(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc, self.proj = nn.Linear(dim, hidden), nn.Linear(hidden, dim)

    def forward(self, x):
        return self.proj(F.gelu(self.fc(x)))


def init_weights(m: nn.Module):
    if isinstance(m, (nn.Linear, nn.Embedding)):
        nn.init.normal_(m.weight, std=0.02)
    if isinstance(m, nn.Linear):
        nn.init.zeros_(m.bias)


class SelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads, self.qkv, self.proj = heads, nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)

    def forward(self, x, mask=None, prefix_kv=None):
        """x (B, S, C); prefix_kv: (k, v) (B, heads, N, hs) of N earlier tokens, keys before x's."""
        q, k, v = (split_heads(t, self.heads) for t in self.qkv(x).chunk(3, dim=-1))
        if prefix_kv is not None:
            k, v = torch.cat([prefix_kv[0], k], 2), torch.cat([prefix_kv[1], v], 2)
        return self.proj(attention(q, k, v, mask).transpose(1, 2).flatten(2))  # (B, S, C)


class VLMLayer(nn.Module):
    """One pre-norm transformer layer."""
    def __init__(self, cfg: LiraConfig):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(cfg.width), nn.LayerNorm(cfg.width)
        self.attn, self.mlp = SelfAttention(cfg.width, cfg.heads), MLP(cfg.width, cfg.mlp_hidden)

    def forward(self, x, mask, prefix_kv=None):
        x = x + self.attn(self.ln1(x), mask, prefix_kv)
        return x + self.mlp(self.ln2(x))

    def prefix_kv(self, prefix):
        """The (k, v) (B, heads, N, hs) that tokens (B, N, D) entering it offer later tokens."""
        C, qkv = prefix.shape[-1], self.attn.qkv
        kv = F.linear(self.ln1(prefix), qkv.weight[C:], qkv.bias[C:])  # (B, N, 2C): no queries
        return tuple(split_heads(t, self.attn.heads) for t in kv.chunk(2, dim=-1))


def images_to_float(images: torch.Tensor) -> torch.Tensor:
    """The one place images change type: uint8 (B, px, px, 3) -> float (B, 3, px, px) in [-1, 1]."""
    if images.dtype != torch.uint8 or images.dim() != 4 or images.shape[-1] != 3:
        raise ValueError(f"images: expected uint8 (B, px, px, 3), got {images.dtype} "
                         f"{tuple(images.shape)}")
    return images.permute(0, 3, 1, 2).float().div(127.5).sub(1.0)  # (B, 3, px, px)


class VisionEncoder(nn.Module):
    """One camera -> tokens (B, grid^2 + K, D), keypoints (B, K, 2): a conv stem (FiLM by the words,
    ours), patches, K spatial-softmax keypoints (sub-patch places). No stem, K = 0: ViT patchify."""
    def __init__(self, cfg: LiraConfig):
        super().__init__()
        chans = (3, *cfg.stem_channels)
        self.stem = nn.ModuleList(nn.Conv2d(c_in, c_out, 3, stride=2, padding=1)
                                  for c_in, c_out in zip(chans[:-1], chans[1:]))
        self.film = nn.Linear(cfg.width, 2 * chans[1]) if cfg.film else None
        k = cfg.patch_size // 2 ** len(cfg.stem_channels)
        self.patchify = nn.Conv2d(chans[-1], cfg.width, k, stride=k)
        self.pos = nn.Parameter(torch.randn(cfg.grid ** 2, cfg.width) * 0.02)
        self.keypoints = nn.Conv2d(chans[-1], cfg.keypoints, 1) if cfg.keypoints else None
        if self.keypoints is not None:
            self.kp_embed = nn.Parameter(torch.randn(cfg.keypoints, cfg.width) * 0.02)
            self.kp_proj = nn.Linear(2, cfg.width)
            # starts sharp: under a flat softmax the gradient that moves a keypoint is ~1/(h*w)
            self.kp_log_temp = nn.Parameter(torch.tensor(math.log(10.0)))

    def forward(self, x, text_summary):  # x (B, 3, px, px), text_summary (B, D)
        for j, conv in enumerate(self.stem):
            x = F.relu(conv(x))  # (B, C, px/2^(j+1), px/2^(j+1))
            if j == 0 and self.film is not None:
                gamma, beta = self.film(text_summary)[:, :, None, None].chunk(2, dim=1)
                x = x * (1 + gamma) + beta  # (B, C, s, s)
        tokens = self.patchify(x).flatten(2).transpose(1, 2) + self.pos  # (B, grid^2, D)
        if self.keypoints is None:
            return tokens, None
        h, w = x.shape[2:]
        heat = (self.keypoints(x).flatten(2) * self.kp_log_temp.exp()).softmax(-1)  # (B, K, h*w)
        gy, gx = torch.meshgrid(torch.linspace(-1, 1, h, device=x.device),
                                torch.linspace(-1, 1, w, device=x.device), indexing="ij")
        kp = heat @ torch.stack([gx.flatten(), gy.flatten()], -1)  # (B, K, 2): expected (x, y)
        return torch.cat([tokens, self.kp_proj(kp) + self.kp_embed], dim=1), kp  # (B, grid^2+K, D)


class TinyVLM(nn.Module):
    """[words; agentview, wrist (grid^2 patches, then K keypoints, each); LIRA Queries]
    (words_first, ours; else cameras first) -> L layers, causal, padded words masked as in
    Qwen2.5, no final norm. forward -> (L+1 hidden states (B, N+M, D), 0 = embeddings, as HF
    returns them; task_valid (B, N), False at padded words; keypoints per camera)."""
    def __init__(self, cfg: LiraConfig):
        super().__init__()
        self.cfg = cfg
        self.cameras = nn.ModuleList(VisionEncoder(cfg) for _ in range(2))  # agentview, wrist
        self.word_embed = nn.Embedding(len(VOCAB), cfg.width)
        self.word_pos = nn.Parameter(torch.randn(cfg.max_words, cfg.width) * 0.02)
        self.query = LiraQuery(cfg)
        self.layers = nn.ModuleList(VLMLayer(cfg) for _ in range(cfg.layers))
        attend = cfg.film and cfg.film_words == "attention"  # u: 0 at init, the words' mean
        self.film_query = nn.Parameter(torch.zeros(cfg.width)) if attend else None  # u

    def forward(self, images: Sequence[torch.Tensor], words: torch.Tensor):
        word_valid = words != 0  # (B, max_words)
        w = self.word_embed(words)  # (B, max_words, D)
        summary = self.word_summary(w, word_valid)  # (B, D)
        cams = [enc(images_to_float(img), summary) for enc, img in zip(self.cameras, images)]
        image_tokens = torch.cat([c for c, _ in cams], 1)  # (B, 2*(grid^2+K), D)
        image_valid = torch.ones(image_tokens.shape[:2], dtype=torch.bool, device=w.device)
        parts = [(w + self.word_pos, word_valid), (image_tokens, image_valid)]
        parts = parts if self.cfg.words_first else parts[::-1]
        task_valid = torch.cat([v for _, v in parts], dim=1)  # (B, N)
        x = torch.cat([t for t, _ in parts] + [self.query(words.shape[0])], 1)  # (B, S = N+M, D)
        hidden, mask = [x], self.mask(task_valid)  # (B, 1, S, S)
        for layer in self.layers:
            hidden.append(layer(hidden[-1], mask))
        return tuple(hidden), task_valid, [kp for _, kp in cams]

    def word_summary(self, w, word_valid):
        """FiLM's input from the words w (B, max_words, D): their mean, blind to their order
        ("red, then blue" = "blue, then red"); or (film_words="attention", ours) sum_j a_j w_j,
        a = softmax_j((w_j + word_pos_j) . u) over the valid words, one learned u."""
        if self.film_query is None:
            return (w * word_valid[..., None]).sum(1) / word_valid.sum(1, keepdim=True).clamp(min=1)
        scores = ((w + self.word_pos) @ self.film_query).masked_fill(~word_valid, -1e9)  # (B, W)
        return (scores.softmax(-1)[..., None] * w * word_valid[..., None]).sum(1)  # (B, D)

    def mask(self, task_valid):  # bool (B, 1, S, S), True: attend
        """Causal, padded words keys to none but themselves (no row all masked: empty texts)."""
        valid = F.pad(task_valid, (0, self.cfg.queries), value=True)  # (B, S)
        S = valid.shape[1]
        causal = torch.ones(S, S, dtype=torch.bool, device=valid.device).tril()
        return (causal & valid[:, None, None, :]) | torch.eye(S, dtype=torch.bool,
                                                              device=valid.device)

    def query_features(self, task_inputs: torch.Tensor, task_valid: torch.Tensor):
        """R (B, L, M, D), forward's, from the task tokens' states entering each layer,
        task_inputs (B, L, N, D): causal layers, queries last, so no task token sees a query and
        their states can be cached once per frame (train.py); the M queries alone run here."""
        mask = self.mask(task_valid)[:, :, -self.cfg.queries:]  # (B, 1, M, N+M): the queries' rows
        x, feats = self.query(task_inputs.shape[0]), []  # (B, M, D)
        for l, layer in enumerate(self.layers):
            x = layer(x, mask, layer.prefix_kv(task_inputs[:, l]))  # (B, M, D)
            feats.append(x)
        return torch.stack(feats, dim=1)  # (B, L, M, D)


# Lower-case words (others: <unk>); their order and number fix the embedding rows and the init.
VOCAB = ("<pad> <unk> the a an this that it its of on onto in into to at and then with from over "
         "top up down put place pick lift move set drop grab take bring carry transfer stack leave "
         "lay red green blue yellow orange purple white black gray grey pink brown cube block box "
         "plate dish tray table object one thing item please could would you can kindly i want "
         "need like me robot now carefully gently left right front back near far big small other "
         "first where does sit sits which leftmost rightmost frontmost backmost nearest gripper "
         "hold yes no behind middle").split()
VOCAB_INDEX = {w: k for k, w in enumerate(VOCAB)}  # word -> id, built once


def tokenize(texts: Sequence[str], max_words: int) -> torch.Tensor:
    """Lower case, no punctuation, VOCAB ids (else <unk>), truncated or padded: (B, max_words)."""
    out = torch.zeros(len(texts), max_words, dtype=torch.long)
    for b, text in enumerate(texts):
        words = re.findall(r"[a-z]+", text.lower())[:max_words]
        out[b, :len(words)] = torch.tensor([VOCAB_INDEX.get(w, 1) for w in words], dtype=torch.long)
    return out


# --- Checkpoints: torch.load(weights_only=True), every failure one line -----------------------
CHECKPOINT_FORMAT = "lira-policy-v1"


def read_checkpoint(path: str, map_location="cpu", fmt: str = CHECKPOINT_FORMAT) -> dict:
    """torch.load(weights_only=True) with one-line errors for a missing or foreign file."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 (whatever fails to unpickle is not a checkpoint)
        raise ValueError(f"{path}: not a lira checkpoint ({type(e).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != fmt:
        raise ValueError(f"{path}: not a lira checkpoint (expected format {fmt!r})")
    return payload


def load_checkpoint(path: str, cfg: LiraConfig | None = None):
    """(policy in eval mode, payload); with cfg given, one of another config is refused."""
    payload, names = read_checkpoint(path), [f.name for f in fields(LiraConfig)]
    saved, state = payload.get("config"), payload.get("state_dict")
    if not isinstance(saved, dict) or not isinstance(state, dict):
        raise ValueError(f"{path}: the checkpoint has no model config or weights: it is damaged")
    if unknown := sorted(set(saved) - set(names)):
        raise ValueError(f"{path}: the checkpoint's config has unknown keys {unknown}: written by "
                         f"another version of lira.py")
    try:
        saved = LiraConfig(**saved)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: the checkpoint's config is invalid ({e})") from None
    show = lambda v: (" ".join(map(str, v)) or "none") if isinstance(v, tuple) else str(v) or "''"
    if diff := [f"{k}: checkpoint {show(getattr(saved, k))}, expected {show(getattr(cfg, k))}"
                for k in names if cfg is not None and getattr(saved, k) != getattr(cfg, k)]:
        raise ValueError(f"{path}: checkpoint config does not match: " + "; ".join(diff))
    policy = LiraPolicy(saved)
    try:
        policy.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError) as e:  # another version of lira.py wrote it
        last = (str(e).strip().splitlines() or ["?"])[-1].strip()  # torch names the key there
        raise ValueError(f"{path}: weights do not fit this LiraPolicy ({last})") from None
    if bad := [k for k, v in state.items() if v.is_floating_point() and not v.isfinite().all()]:
        raise ValueError(f"{path}: non-finite weights in {bad[0]} and {len(bad) - 1} more "
                         f"tensors: the checkpoint is damaged")
    steps = (payload.get("train_config") or {}).get("n_action_steps")
    if isinstance(steps, int) and 1 <= steps <= saved.chunk:
        policy.n_action_steps = steps  # what its evaluation executed
    return policy.eval(), payload


# --- python lira.py: what each PFB reads, and what LIRA costs in parameters -------------------
def routing_table(cfg: LiraConfig) -> list:
    """[(PFB i, routed layers, query tokens, keys attended: X, [R~; E^p] and T)]."""
    ids = torch.arange(cfg.layers).view(1, cfg.layers, 1, 1)  # (1, L, 1, 1): each entry its layer
    layers = [route_window(ids, c, r).flatten().tolist() for c, r in routing_windows(cfg)]
    return [(i, ls, len(ls) * cfg.queries, cfg.chunk + len(ls) * cfg.queries + 1 + cfg.n_task)
            for i, ls in enumerate(layers)]


def proprio_share(cfg: LiraConfig) -> list:
    """Per PFB, E^p's share of the routed softmax [R~^(i); E^p] under uniform attention, 1/(W*M+1):
    a wider window dilutes it (paper size: 1/65 one-to-one, 1/193 LIRA inside, 1/1537 global)."""
    return [1.0 / (n_query + 1) for _, _, n_query, _ in routing_table(cfg)]


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_table(cfg: LiraConfig) -> dict:
    """Parameters per part, counted on the meta device (no memory, works for the paper size)."""
    with torch.device("meta"):
        p = LiraPolicy(cfg)
    parts = {"vision": p.vlm.cameras, "words": p.vlm.word_embed, "LIRA queries": p.vlm.query,
             "VLM layers": p.vlm.layers, "action decoder": p.decoder}
    table = {k: count_parameters(m) for k, m in parts.items()}
    table["words"] += p.vlm.word_pos.numel()
    return {**table, "total": count_parameters(p)}


def report(name: str, cfg: LiraConfig):
    """One-to-one and cfg's routing side by side: routing_table, proprio_share, parameters."""
    base = replace(cfg, routing="one-to-one")
    print(f"\n=== {name}: D={cfg.width} L={cfg.layers} M={cfg.queries} N={cfg.n_task} "
          f"H={cfg.chunk} A={cfg.action_dim} d={cfg.decoder_width} ===")
    head = f"  {'VLM layers':<13}{'queries':>8}{'keys':>6}{'E^p share':>10}"
    print(f"       {'one-to-one (VLA-Adapter)':<39}lira r={cfg.radius} (Eq. 1)\n  PFB{head}{head}")
    cells = [[f"  {ls!s:<13}{nq:>8}{nk:>6}{s:>10.4f}" for (_, ls, nq, nk), s in
              zip(routing_table(c), proprio_share(c))] for c in (base, cfg)]
    rows = [f"  {i:>3}{a}{b}" for i, (a, b) in enumerate(zip(*cells))]
    print("\n".join(rows if len(rows) <= 8 else rows[:3] + ["  ..."] + rows[-3:]))
    tables = [parameter_table(base), parameter_table(cfg)]
    print(f"\n  {'parameters':<16}{'one-to-one':>14}{'lira':>14}")
    for part in tables[1]:
        print(f"  {part:<16}{tables[0][part]:>14,}{tables[1][part]:>14,}")
    print("  LIRA adds " + ("no parameter" if tables[0] == tables[1] else "PARAMETERS") + "; E^p "
          "share: 1/(W*M+1), E^p's part of the routed softmax under uniform attention")


def main(argv=None):
    import argparse
    p = argparse.ArgumentParser(description="What each PFB reads under one-to-one and LIRA "
                                "routing, and the parameters of each (timings: study.py --profile)")
    p.add_argument("--preset", choices=["tiny", "paper_sized", "both"], default="both")
    preset = p.parse_args(argv).preset
    for name in ("tiny", "paper_sized") if preset == "both" else (preset,):
        report(name, getattr(LiraConfig, name)())


if __name__ == "__main__":
    main()
