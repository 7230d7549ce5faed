"""LIRA: Local cross-layer Information Routing for vision-language-Action decoding.

One file, read top to bottom next to the paper (../shared/lira_paper.tex), in its order:

    configuration                       LiraConfig (tiny and paper presets), TOPOLOGIES
    Sec. 3.1  depth-aligned interface   SelfAttention, VLMLayer, VisionEncoder, LiraQuery,
                                        TinyVLM, split_features; gather_queries (HF recipe)
    Sec. 3.2  local cross-layer routing window_layers, route_window (Eq. 1), routing_table;
                                        BridgeAttention, ParallelFusionBlock (Eq. 2), ActionDecoder
    Sec. 3.3  action prediction         the output head (in ActionDecoder), l1_chunk_loss (Eq. 3)
    the policy                          LiraPolicy: normalisation, forward -> (loss, info),
                                        predict_chunk
    infrastructure                      tokenize, checkpoints, parameter_table, python lira.py

Symbols (used in every shape comment):
    B  batch                     L  VLM layers (= number of PFBs)
    M  LIRA Query tokens         N  task tokens (image patches + keypoints + words)
    H  action chunk length       A  action dim          P  proprio dim
    D  VLM width                 d  decoder width       W  routed layers |W_r(i)|
    S  sequence length           T  task-token features T^(i): (B, N, D)
    R  LIRA Query features R^(l): (B, M, D), stacked over layers (B, L, M, D)

Index convention: the paper indexes layers 1..L; the code indexes PFBs and VLM layers 0..L-1, so
PFB i (0-based) is matched to VLM layer i, i.e. to HF ``hidden_states[i + 1]`` (index 0 is the
embedding output).

Shape trace of the paper preset (LiraConfig.paper(): D=896, L=24, M=64, H=8, A=7, d=512;
N = 2 cameras x 16^2 patches + 32 words = 544; routing_table gives the key counts, and
test_paper_preset_shapes checks them):

    VLM input              (B, 544 + 64, 896): the task tokens, then the M LIRA Query tokens
    hidden states          25 x (B, 608, 896): the embeddings, then one per VLM layer
    split_features         T^(l) (B, 544, 896) per layer; R stacked (B, 24, 64, 896)
    PFB i, Action Queries  X (B, 8, 512) attend to 8 self keys, W*64 routed query keys R~^(i)
                           + 1 proprio key E^p, and 544 task keys T^(i):
                             PFB 0   layers [0, 1]      128 + 1
                             PFB 5   layers [4, 5, 6]   192 + 1
                             PFB 23  layers [22, 23]    128 + 1
    output head            (B, 8, 512) -> (B, 8, 7)

``route_window``, ``gather_queries`` and ``l1_chunk_loss`` depend on torch alone: paste them
into another codebase. Nothing runs on import; ``python lira.py`` prints, per preset, routing
tables, the share E^p gets of the routed softmax, parameter counts and a decoder benchmark.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
import time
from dataclasses import asdict, dataclass, fields
from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------

# Routing topologies as data: the paper's window-width ablation (Table 7: matched layer only,
# two-, three-, four-layer, global) and its query-budget control (Table 5, "last-layer LIRA
# Query"). Each entry is (layers before, layers after) the matched layer; None means "cfg.radius
# on both sides". Even widths cannot be centred: the extra layer goes to the deeper side (our
# choice: two-layer = {i, i+1}, four-layer = {i-1, ..., i+2}), and every window is clipped to
# [0, L-1], as Eq. 1 clips LIRA's. The other topologies of Table 6 (flashback, column-wise,
# Q-Former) are not implemented.
TOPOLOGIES = {
    "one-to-one": (0, 0),  # VLA-Adapter: the matched layer only
    "lira": None,  # Eq. 1: {l : |l - i| <= r}, r = cfg.radius
    "two-layer": (0, 1),
    "four-layer": (1, 2),
    "global": "all",  # every VLM layer feeds every PFB
    "last-layer": "last",  # every PFB gets the last layer's queries (window of r = 0 at L-1)
}
BRIDGE_FORMS = ("separate", "joint")  # Bridge Attention: see BridgeAttention
CONDITIONS = ("both", "task", "query")  # what a PFB attends to besides itself (Fig. 3 ablation)
AUX_READS = ("last", "all", "each", "task", "keypoints", "decoder")  # aux_head's input (LiraConfig)


@dataclass
class LiraConfig:
    # --- observations --------------------------------------------------------------------
    image_size: int = 64  # both cameras, square, pixels
    n_cameras: int = 2  # third-person (agentview) and gripper (wrist) view
    patch_size: int = 32  # pixels per patch side -> (image_size / patch_size)^2 patches/camera
    stem_channels: tuple = (16, 32)  # stride-2 3x3 convs before patchify; () = plain ViT patchify
    keypoints: int = 16  # spatial-softmax keypoint tokens per camera (0 = none)
    film: bool = True  # instruction modulates the conv stem (early fusion); needs stem_channels
    max_words: int = 12  # instruction tokens, padded; >= sim.MAX_INSTRUCTION_WORDS: none is cut
    words_first: bool = True  # VLM input order [words; cameras; queries] instead of Prismatic's
    #                           [cameras; words; queries] (paper preset): see TinyVLM
    proprio_dim: int = 8  # P
    # --- VLM stand-in -------------------------------------------------------------------
    width: int = 64  # D
    layers: int = 4  # L, also the number of PFBs
    heads: int = 4
    mlp_hidden: int = 128
    queries: int = 8  # M, LIRA Query tokens
    # --- action decoder -------------------------------------------------------------------
    chunk: int = 8  # H, actions predicted per call
    action_dim: int = 4  # A
    decoder_width: int = 64  # d
    decoder_heads: int = 4
    decoder_mlp_hidden: int = 128
    # --- routing (Sec. 3.2) -------------------------------------------------------------
    routing: str = "lira"  # one of TOPOLOGIES
    radius: int = 1  # r of Eq. 1 (used by routing="lira")
    bridge: str = "separate"  # Bridge Attention: "separate" softmaxes or "joint" (VLA-Adapter)
    condition: str = "both"  # "both" (paper), "task" (T^(i) and E^p) or "query" ([R~; E^p])
    # --- auxiliary training heads (not in the paper; training signal only; off = 0) -------
    aux_dim: int = 0  # privileged target regressed from the features aux_layers names
    scene_dim: int = 0  # privileged target regressed from all cameras' keypoints
    aux_weight: float = 1.0
    aux_layers: str = "each"  # aux_head reads: "each" (every layer's queries, own probe, full
    #                           weight each: favours no topology), "last" (R^(L) only: the
    #                           routing study's reading), "all" layers' queries, one shared probe,
    #                           "task" (the last layer's task tokens, routed alike by all),
    #                           "keypoints" (the cameras' keypoints, before any routing) or
    #                           "decoder" (the last PFB's Action Queries: every topology alike)

    def __post_init__(self):
        channels = self.stem_channels
        if isinstance(channels, (str, bytes)) or not hasattr(channels, "__iter__"):
            raise ValueError(f"stem_channels={self.stem_channels!r}: expected a tuple of channel "
                             f"counts, e.g. (16, 32), or () for none")
        self.stem_channels = tuple(self.stem_channels)
        for name in ("image_size", "n_cameras", "patch_size", "keypoints", "max_words",
                     "proprio_dim", "width", "layers", "heads", "mlp_hidden", "queries", "chunk",
                     "action_dim", "decoder_width", "decoder_heads", "decoder_mlp_hidden",
                     "radius", "aux_dim", "scene_dim"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"{name}={v!r}: expected an integer")
        if any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in self.stem_channels):
            raise ValueError(f"stem_channels={self.stem_channels}: expected positive integers")
        if self.routing not in TOPOLOGIES:
            raise ValueError(f"routing={self.routing!r}: expected one of {sorted(TOPOLOGIES)}")
        if self.aux_layers not in AUX_READS:
            raise ValueError(f"aux_layers={self.aux_layers!r}: expected one of {AUX_READS}")
        if self.bridge not in BRIDGE_FORMS:
            raise ValueError(f"bridge={self.bridge!r}: expected one of {BRIDGE_FORMS}")
        if self.condition not in CONDITIONS:
            raise ValueError(f"condition={self.condition!r}: expected one of {CONDITIONS}")
        if self.radius < 0:
            raise ValueError(f"radius={self.radius}: expected r >= 0 (0 = one-to-one)")
        for name in ("image_size", "patch_size", "width", "layers", "heads", "queries", "chunk",
                     "action_dim", "decoder_width", "decoder_heads", "proprio_dim", "max_words",
                     "mlp_hidden", "decoder_mlp_hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}: expected a positive integer")
        for name in ("keypoints", "aux_dim", "scene_dim"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)}: expected an integer >= 0 "
                                 f"(0 = off)")
        if self.n_cameras != 2:
            raise ValueError(f"n_cameras={self.n_cameras}: expected 2 (agentview and wrist: "
                             f"sim.py renders exactly these two)")
        if not math.isfinite(float(self.aux_weight)) or self.aux_weight < 0:
            raise ValueError(f"aux_weight={self.aux_weight}: expected a finite number >= 0")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size={self.image_size} is not a multiple of "
                             f"patch_size={self.patch_size}: change one of them")
        down = 2 ** len(self.stem_channels)
        if self.patch_size % down:
            raise ValueError(f"patch_size={self.patch_size} must be a multiple of the stem's "
                             f"downsampling 2^{len(self.stem_channels)}={down}")
        if self.width % self.heads or self.decoder_width % self.decoder_heads:
            raise ValueError("width must be divisible by heads and decoder_width by decoder_heads")
        if self.scene_dim and not self.keypoints:
            raise ValueError("scene_dim > 0 reads the keypoints: set keypoints > 0 or scene_dim=0")
        if self.aux_dim and self.aux_layers == "keypoints" and not self.keypoints:
            raise ValueError("aux_layers='keypoints' reads the keypoints: set keypoints > 0 or "
                             "choose another aux_layers")
        if (self.film or self.keypoints) and not self.stem_channels:
            raise ValueError("film and keypoints act on conv-stem features: set stem_channels "
                             "or film=False, keypoints=0")

    @classmethod
    def tiny(cls, **overrides) -> "LiraConfig":
        """Trains on a laptop CPU in minutes (64 px, D=64, L=4, M=8), with the auxiliary heads
        on (the named cube and plate: 12 numbers; every object: 24; see train.aux_targets)."""
        return cls(**{"aux_dim": 12, "scene_dim": 24, **overrides})

    @classmethod
    def paper(cls, **overrides) -> "LiraConfig":
        """The paper's configuration where known. Where each number comes from:

        the LIRA paper (Sec. 4.1)   M=64 LIRA Queries, r=1, two cameras, a Qwen2.5-0.5B backbone,
                                    and (Sec. 3.1) as many PFBs as VLM layers;
        Qwen2.5-0.5B config.json    D=896, L=24, 14 heads, MLP 4864 (its SwiGLU MLP and 2 KV
                                    heads are not reproduced: our layers are plain pre-norm
                                    multi-head attention + GELU MLP);
        VLA-Adapter's code          H=8, A=7, P=8 (prismatic/vla/constants.py, LIBERO); 224 px
                                    images in 14 px patches, 16^2 per camera (its VLM is
                                    prism-qwen25-extra-dinosiglip-224px-0_5b, finetune.py);
                                    8 decoder heads (prismatic/models/action_heads.py);
        our choice                  decoder width d=512 and FFN 2048 (VLA-Adapter's head uses
                                    d = D = 896 and an FFN of one 896 x 896 linear + ReLU),
                                    32 instruction words, a plain ViT patchify for the encoder.
        """
        sizes = dict(image_size=224, patch_size=14, stem_channels=(), keypoints=0, film=False,
                     words_first=False,
                     max_words=32, width=896, layers=24, heads=14, mlp_hidden=4864, queries=64,
                     chunk=8, action_dim=7, proprio_dim=8, decoder_width=512, decoder_heads=8,
                     decoder_mlp_hidden=2048)
        return cls(**{**sizes, **overrides})

    # Derived sizes --------------------------------------------------------------------------
    @property
    def grid(self) -> int:  # patches per image side
        return self.image_size // self.patch_size

    @property
    def n_task(self) -> int:  # N: task tokens per sample
        return self.n_cameras * (self.grid ** 2 + self.keypoints) + self.max_words

    @property
    def vocab_size(self) -> int:
        return len(VOCAB)


# ---------------------------------------------------------------------------------------------
# Sec. 3.1: the VLM, its LIRA Query tokens, and the features T^(l), R^(l)
# ---------------------------------------------------------------------------------------------

# The paper's VLM is a Prismatic-style ViT + Qwen2.5-0.5B. None can be downloaded here, so a small
# VLM of the same shape (tokens in, L+1 hidden states out, HF convention) is trained with the
# policy. Its building blocks come first; `attention` also serves Bridge Attention (Sec. 3.2).

def attention(q, k, v, mask=None):
    """Scaled dot-product attention, batch-first. q (B, h, Sq, hs), k/v (B, h, Sk, hs);
    mask: bool, broadcastable to (B, h, Sq, Sk), True = may attend."""
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)


class SelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, mask=None):
        B, S, C = x.shape  # S: sequence length (T is the task-token features)
        q, k, v = self.qkv(x).split(C, dim=2)
        q, k, v = (t.view(B, S, self.heads, C // self.heads).transpose(1, 2) for t in (q, k, v))
        y = attention(q, k, v, mask)  # (B, heads, S, hs)
        return self.proj(y.transpose(1, 2).reshape(B, S, C))  # (B, S, C)


class MLP(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc = nn.Linear(dim, hidden)
        self.proj = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.proj(F.gelu(self.fc(x)))


class VLMLayer(nn.Module):
    """One pre-norm transformer layer of the VLM stand-in."""

    def __init__(self, cfg: LiraConfig):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(cfg.width), nn.LayerNorm(cfg.width)
        self.attn = SelfAttention(cfg.width, cfg.heads)
        self.mlp = MLP(cfg.width, cfg.mlp_hidden)

    def forward(self, x, mask):
        x = x + self.attn(self.ln1(x), mask)
        x = x + self.mlp(self.ln2(x))
        return x


def images_to_float(images: torch.Tensor) -> torch.Tensor:
    """The one place images change type: uint8 (B, px, px, 3) -> float (B, 3, px, px) in [-1, 1]
    (px = cfg.image_size)."""
    if images.dtype != torch.uint8 or images.dim() != 4 or images.shape[-1] != 3:
        raise ValueError(f"images: expected uint8 (B, px, px, 3), got {images.dtype} "
                         f"{tuple(images.shape)}")
    return images.permute(0, 3, 1, 2).float().div(127.5).sub(1.0)  # (B, 3, px, px)


class VisionEncoder(nn.Module):
    """One camera -> task tokens: patch tokens, plus spatial-softmax keypoint tokens.

    The paper's VLM is a Prismatic ViT + Qwen2.5; here a small conv stem (optionally modulated
    by the instruction: FiLM, an early fusion that stays inside the VLM) feeds a patchify conv.
    Keypoints (the expected (x, y) of K softmax maps) locate small objects to sub-patch
    precision, which the coarse patch grid alone does not. With stem_channels=() and keypoints=0
    this is a plain ViT patch embedding (the paper preset).
    forward(img (B, 3, px, px), text_summary (B, D)) -> tokens (B, grid^2 + K, D), keypoints
    (B, K, 2) in [-1, 1] (None without keypoints).
    """

    def __init__(self, cfg: LiraConfig):
        super().__init__()
        chans = (3,) + cfg.stem_channels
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
            # Learned softmax temperature, starting sharp: with a flat softmax the gradient that
            # moves a keypoint onto a small object is ~1/(h*w) and learning stalls.
            self.kp_log_temp = nn.Parameter(torch.tensor(math.log(10.0)))

    def forward(self, img, text_summary):
        x = img  # (B, 3, px, px)
        for j, conv in enumerate(self.stem):
            x = F.relu(conv(x))  # (B, C, px/2^(j+1), px/2^(j+1))
            if j == 0 and self.film is not None:
                gamma, beta = self.film(text_summary)[:, :, None, None].chunk(2, dim=1)
                x = x * (1 + gamma) + beta  # (B, C, s, s)
        tokens = self.patchify(x).flatten(2).transpose(1, 2) + self.pos  # (B, grid^2, D)
        if self.keypoints is None:
            return tokens, None
        B, _, h, w = x.shape
        logits = self.keypoints(x).flatten(2) * self.kp_log_temp.exp()  # (B, K, h*w)
        heat = logits.softmax(dim=-1)
        ys = torch.linspace(-1, 1, h, device=x.device)
        xs = torch.linspace(-1, 1, w, device=x.device)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        coords = torch.stack([grid_x.flatten(), grid_y.flatten()], dim=-1)  # (h*w, 2)
        kp = heat @ coords  # (B, K, 2): expected image coordinates
        return torch.cat([tokens, self.kp_proj(kp) + self.kp_embed], dim=1), kp  # (B, grid^2+K, D)


class LiraQuery(nn.Module):
    """M learnable LIRA Query tokens appended to the VLM input (Sec. 3.1)."""

    def __init__(self, cfg: LiraConfig):
        super().__init__()
        self.tokens = nn.Parameter(torch.randn(cfg.queries, cfg.width) * 0.02)

    def forward(self, B: int):
        return self.tokens.expand(B, -1, -1)  # (B, M, D)


class TinyVLM(nn.Module):
    """Prismatic-style stand-in: [camera tokens; word tokens; LIRA Query tokens] -> L layers.

    Attention is causal with padded words masked, as in the decoder-only Qwen2.5 it stands for:
    the LIRA Queries come last and see everything. So in Prismatic's order no camera token
    ever sees the instruction (only FiLM, in the stem, does). cfg.words_first puts the words
    first, [words; cameras; queries], so that every camera token can attend to them: a choice
    for a VLM trained from scratch (a pretrained one arrives grounded); routing is unaffected,
    since T^(l) stays depth-aligned and the queries stay last. forward returns (hidden, task_valid,
    keypoints): hidden in the HF convention, a tuple of L+1 hidden states (B, N+M, D) with
    index 0 = embeddings; task_valid (B, N) False at padded words; keypoints, per camera,
    (B, K, 2) image coordinates in [-1, 1] or None. There is no final norm, so all L+1 states
    are alike (in HF's Qwen2 the last one is normed: see gather_queries).
    """

    def __init__(self, cfg: LiraConfig):
        super().__init__()
        self.cfg = cfg
        self.cameras = nn.ModuleList(VisionEncoder(cfg) for _ in range(cfg.n_cameras))
        self.word_embed = nn.Embedding(cfg.vocab_size, cfg.width)
        self.word_pos = nn.Parameter(torch.randn(cfg.max_words, cfg.width) * 0.02)
        self.query = LiraQuery(cfg)
        self.layers = nn.ModuleList(VLMLayer(cfg) for _ in range(cfg.layers))

    def forward(self, images: Sequence[torch.Tensor], words: torch.Tensor):
        B = words.shape[0]
        word_valid = words != 0  # (B, max_words)
        w = self.word_embed(words)  # (B, max_words, D)
        summary = (w * word_valid[..., None]).sum(1) / word_valid.sum(1, keepdim=True).clamp(min=1)
        cams = [enc(images_to_float(img), summary) for enc, img in zip(self.cameras, images)]
        image_tokens = [c for c, _ in cams]
        image_valid = torch.ones(B, sum(c.shape[1] for c in image_tokens), dtype=torch.bool,
                                 device=words.device)  # (B, cams*(grid^2+K))
        if self.cfg.words_first:
            tokens = [w + self.word_pos, *image_tokens, self.query(B)]  # [T; R] inputs
            task_valid = torch.cat([word_valid, image_valid], dim=1)  # (B, N)
        else:
            tokens = [*image_tokens, w + self.word_pos, self.query(B)]
            task_valid = torch.cat([image_valid, word_valid], dim=1)  # (B, N)
        x = torch.cat(tokens, dim=1)  # (B, S = N+M, D)
        S = x.shape[1]
        queries_valid = torch.ones(B, self.cfg.queries, dtype=torch.bool, device=x.device)
        valid = torch.cat([task_valid, queries_valid], dim=1)  # (B, S)
        causal = torch.ones(S, S, dtype=torch.bool, device=x.device).tril()
        # every position may attend to itself, so that a padded word with no valid key before
        # it (an empty instruction, words first) gets no all-masked softmax row; padded
        # positions are never keys, so nothing else sees them
        mask = (causal[None, None] & valid[:, None, None, :]) | torch.eye(
            S, dtype=torch.bool, device=x.device)  # (B, 1, N+M, N+M)
        hidden = [x]
        for layer in self.layers:
            x = layer(x, mask)
            hidden.append(x)
        return tuple(hidden), task_valid, [kp for _, kp in cams]


def split_features(hidden_state: torch.Tensor, M: int):
    """One layer's hidden state (B, N+M, D) -> task-token features T (B, N, D) and LIRA Query
    features R (B, M, D). The queries are the last M positions because TinyVLM puts them last
    and pads nothing after them; with an HF VLM, select them with gather_queries instead."""
    return hidden_state[:, :-M], hidden_state[:, -M:]


def gather_queries(hidden_states, query_mask: torch.Tensor) -> torch.Tensor:
    """HF hidden states -> the LIRA Query features R (B, L, M, D) that route_window takes.

    hidden_states: the L+1 tensors (B, S, D) of an HF ``output_hidden_states=True`` call. Index 0,
                   the embedding output, is dropped, so R[:, l] is VLM layer l (0-based).
    query_mask:    bool (B, S), True at each sample's M LIRA Query positions (the same M in every
                   sample), e.g. ``input_ids == query_token_id``. Queries keep their order.

    Select by mask, never by ``h[:, -M:]``: with right padding the last M positions of a shorter
    sample are padding, and a stop token after the queries (at inference, or in the training
    labels) shifts them by one. VLA-Adapter's finetune.py selects its queries by a label mask too.
    Caveat: most HF decoders (Qwen2 and Llama among them) append the last entry,
    hidden_states[-1], after the model's final norm, unlike the others. VLA-Adapter's code uses
    it as returned; if the last PFB should see a pre-norm state like the others, take that
    layer's output with a forward hook instead.
    """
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


# ---------------------------------------------------------------------------------------------
# Sec. 3.2, Eq. 1: the routing window (route_window is copyable: torch only)
# ---------------------------------------------------------------------------------------------

def window_layers(i: int, r, L: int) -> list:
    """W_r(i) of Eq. 1 as 0-based layer indices, ascending: {l in [0, L) : |l - i| <= r}.

    ``r`` is an int (the paper's centred window) or a pair ``(before, after)`` for the
    uncentrable even widths of the ablations (e.g. ``(0, 1)``: the two-layer window {i, i+1}).
    The window is clipped to the valid range, never shifted: r=1 gives 3 layers inside, 2 at
    the ends; r=0 gives [i]; r >= L-1 gives all L layers.
    """
    layer_ids = torch.arange(L).view(1, L, 1, 1)  # (B=1, L, M=1, D=1): each "feature" is its layer
    return route_window(layer_ids, i, r).flatten().tolist()  # the layers route_window picks


def route_window(layers, i, r=1):
    """Eq. 1: concatenate the LIRA Query features of the layers {l : |l - i| <= r} on the token
    axis, in ascending layer order, clipped to [0, L-1].

    layers: a stacked tensor (B, L, M, D), or a sequence of L tensors (B, M, D).
    i:      0-based PFB index (any integer-like value, e.g. numpy.int64); PFB i is matched to
            VLM layer i, the paper's layer i + 1.
    r:      window radius (an integer >= 0), or (before, after) for an off-centre window.
    returns (B, W * M, D) with W = |W_r(i)|: 3M inside and 2M at the ends for r = 1.

    A contiguous stacked tensor gives a view (the window is a slice: no copy); a sequence is
    concatenated. HF convention: ``output_hidden_states=True`` returns L+1 tensors whose index 0
    is the embedding output; take each layer's query positions by a mask (gather_queries;
    README, "Copying route_window"), never by ``h[:, -M:]`` alone. VLA-Adapter's block i reads
    ``hidden_states[i + 1]``, which is r = 0 here.

    Layer order: Eq. 1 concatenates in ascending order, and so does this function, but the
    routed keys carry no position, so the order does not change the decoder's output
    (test_routed_layer_order_does_not_matter reverses it: the difference is float rounding).
    In VLA-Adapter-Pro, which rotates these keys with RoPE, the order would matter.
    """
    import operator

    def as_int(value, name, lo=0):
        if isinstance(value, bool) or isinstance(value, float):
            raise ValueError(f"{name}={value!r}: expected an integer, not {type(value).__name__}")
        try:
            value = operator.index(value)
        except TypeError:
            raise ValueError(f"{name}={value!r}: expected an integer") from None
        if value < lo:
            raise ValueError(f"{name}={value}: expected an integer >= {lo}")
        return value

    if isinstance(r, (tuple, list)):
        if len(r) != 2:
            raise ValueError(f"r={r!r}: expected an integer >= 0 or a pair (before, after)")
        before, after = as_int(r[0], "r[0]"), as_int(r[1], "r[1]")
    else:
        before = after = as_int(r, "r")
    if isinstance(layers, torch.Tensor):
        if layers.dim() != 4:
            raise ValueError(f"layers: expected a stacked (B, L, M, D) tensor, got shape "
                             f"{tuple(layers.shape)}")
        L = layers.shape[1]
    else:
        layers = list(layers)
        if not layers or not all(isinstance(t, torch.Tensor) and t.dim() == 3 for t in layers):
            raise ValueError("layers: expected a non-empty sequence of (B, M, D) tensors")
        if any(t.shape != layers[0].shape for t in layers):
            raise ValueError(f"layers: all tensors must share one (B, M, D) shape, got "
                             f"{sorted({tuple(t.shape) for t in layers})}")
        L = len(layers)
    i = as_int(i, "i")
    if i >= L:
        raise ValueError(f"i={i}: expected a 0-based PFB index in [0, {L})")
    lo, hi = max(0, i - before), min(L - 1, i + after)  # clipped window [lo, hi]
    if isinstance(layers, torch.Tensor):
        B, _, M, D = layers.shape
        window = layers[:, lo:hi + 1]  # (B, W, M, D), a slice
        return window.reshape(B, (hi - lo + 1) * M, D)  # (B, W*M, D), a view when contiguous
    return torch.cat(layers[lo:hi + 1], dim=1)  # (B, W*M, D)


def routing_window(cfg: LiraConfig, i: int):
    """(centre, r) such that route_window(R, centre, r) gives PFB i's routed queries under
    cfg.routing (TOPOLOGIES). Every topology is a window of route_window: last-layer is the
    window of radius 0 around layer L-1, whatever i is."""
    topo = TOPOLOGIES[cfg.routing]
    if topo is None:
        return i, cfg.radius
    if topo == "all":
        return i, cfg.layers - 1
    if topo == "last":
        return cfg.layers - 1, 0
    return i, topo


def routed_layers(cfg: LiraConfig, i: int) -> list:
    """The 0-based VLM layers whose LIRA Queries PFB i receives, ascending."""
    centre, r = routing_window(cfg, i)
    return window_layers(centre, r, cfg.layers)


def routing_table(cfg: LiraConfig) -> list:
    """[(PFB i, routed layers, query tokens, keys attended)] for printing and tests."""
    rows = []
    for i in range(cfg.layers):
        w = routed_layers(cfg, i)
        n_query = len(w) * cfg.queries if cfg.condition != "task" else 0
        n_task = cfg.n_task if cfg.condition != "query" else 0
        keys = cfg.chunk + (n_query + 1) + n_task  # self + [R~; E^p] + T
        rows.append((i, w, n_query, keys))
    return rows


def proprio_share(cfg: LiraConfig) -> list:
    """Per PFB, the share E^p gets of the routed softmax over [R~^(i); E^p] (the separate Bridge
    form) when attention is uniform: 1 / (W*M + 1). E^p shares that softmax with R~, so a
    routing ablation changes its share too: at the paper size 1/65 = 0.0154 one-to-one,
    1/193 = 0.0052 for an interior LIRA block, 1/1537 = 0.0007 global."""
    return [1.0 / (n_query + 1) for _, _, n_query, _ in routing_table(cfg)]


# ---------------------------------------------------------------------------------------------
# Sec. 3.2, Eq. 2: Bridge Attention, the Parallel Fusion Blocks and the decoder
# ---------------------------------------------------------------------------------------------

class BridgeAttention(nn.Module):
    """Action Queries X attend to themselves, to [R~^(i); E^p], and to T^(i) behind tanh(g).

    The LIRA paper says only that Bridge Attention updates the Action Queries "through
    self-attention and cross-attention" to the conditioning features (Sec. 3.1). The three key
    sets and the gate tanh(g) on the task tokens, g = 0 at init, come from VLA-Adapter: its
    paper's Bridge Attention and its code (prismatic/models/action_heads.py, MLPResNetBlock and
    MLPResNetBlock_Pro). Two forms, chosen by ``cfg.bridge``, with the same parameters:

    "separate" (the default; our choice): three softmaxes, the gate on the task-token output,
        y = W_o [ attn(X, X) + attn(X, [R~; E^p]) + tanh(g) * attn(X, T) ].
      At init the gate shuts the task tokens out, and widening the routed window does not
      dilute the attention paid to T or to X itself. It does dilute E^p, which shares its
      softmax with R~: under uniform attention E^p gets 1/(W*M+1) of it (proprio_share,
      printed by python lira.py).
    "joint" (VLA-Adapter's code): one softmax over [X; R~; E^p; T], with tanh(g) scaling the
      task-token logits. At init every task key has logit 0, so T is averaged in, not shut
      out, and every key set competes: a wider window takes mass from X, E^p and T alike.

    Our additions in both forms: padded words are masked out of T (VLA-Adapter's finetune.py
    takes T from the image patches alone, which need no mask), and the conditioning features
    get a LayerNorm, since VLM layers differ in scale (VLA-Adapter projects them without one).
    ``cfg.condition`` ablates the sources (the paper's conditioning-source figure, Fig. 3):
    "task" drops R~ (E^p stays), "query" drops T. With ``record = True`` the forward keeps
    ``routed_weights`` (B, heads, H, W*M+1): the attention each Action Query pays to each key
    of [R~; E^p] (see attention_mass).
    """

    def __init__(self, cfg: LiraConfig):
        super().__init__()
        d, D = cfg.decoder_width, cfg.width
        self.heads, self.form, self.condition = cfg.decoder_heads, cfg.bridge, cfg.condition
        self.q = nn.Linear(d, d)
        self.kv_self = nn.Linear(d, 2 * d)
        self.kv_query = nn.Linear(D, 2 * d)
        self.kv_task = nn.Linear(D, 2 * d)
        self.ln_query, self.ln_task = nn.LayerNorm(D), nn.LayerNorm(D)
        self.gate = nn.Parameter(torch.zeros(1))  # g
        self.proj = nn.Linear(d, d)
        self.record, self.routed_weights = False, None

    def _heads(self, t):
        B, S, C = t.shape
        return t.view(B, S, self.heads, C // self.heads).transpose(1, 2)  # (B, heads, S, hs)

    def forward(self, x, task, cond, task_valid):
        # x (B, H, d); task T^(i) (B, N, D); cond [R~^(i); E^p] (B, W*M+1, D), or E^p alone
        # (B, 1, D) with condition="task"; task_valid (B, N)
        B, H, d = x.shape
        q = self._heads(self.q(x))  # (B, heads, H, hs)
        k_s, v_s = (self._heads(t) for t in self.kv_self(x).chunk(2, dim=-1))  # (B, heads, H, hs)
        k_c, v_c = (self._heads(t) for t in self.kv_query(self.ln_query(cond)).chunk(2, dim=-1))
        use_task = self.condition != "query"
        if use_task:
            k_t, v_t = (self._heads(t) for t in self.kv_task(self.ln_task(task)).chunk(2, dim=-1))
            task_mask = task_valid[:, None, None, :]  # (B, 1, 1, N)
        gate = torch.tanh(self.gate)
        if self.form == "separate":
            y = attention(q, k_s, v_s) + attention(q, k_c, v_c)  # (B, heads, H, hs)
            if use_task:
                y = y + gate * attention(q, k_t, v_t, task_mask)
            if self.record:
                self.routed_weights = attention_weights(q, k_c).detach()  # (B, heads, H, W*M+1)
        else:  # joint: scaling the task keys by tanh(g) scales their logits q.k by tanh(g)
            keys, values = [k_s, k_c], [v_s, v_c]
            mask = [torch.ones(B, 1, 1, H + k_c.shape[2], dtype=torch.bool, device=x.device)]
            if use_task:
                keys.append(gate * k_t), values.append(v_t)
                mask.append(task_mask.expand(B, 1, 1, -1))
            k, v = torch.cat(keys, 2), torch.cat(values, 2)  # (B, heads, S, hs): S keys in all
            mask = torch.cat(mask, 3)  # (B, 1, 1, S)
            y = attention(q, k, v, mask)  # (B, heads, H, hs)
            if self.record:
                w = attention_weights(q, k, mask)  # (B, heads, H, S)
                self.routed_weights = w[..., H:H + k_c.shape[2]].detach()  # (B, heads, H, W*M+1)
        return self.proj(y.transpose(1, 2).reshape(B, H, d))  # (B, H, d)


def attention_weights(q, k, mask=None):
    """softmax(q k^T / sqrt(hs)) of ``attention``, for diagnostics: (B, h, Sq, Sk)."""
    logits = q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])  # (B, h, Sq, Sk)
    if mask is not None:
        logits = logits.masked_fill(~mask, float("-inf"))
    return logits.softmax(dim=-1)


def attention_mass(weights: torch.Tensor, layers: Sequence[int], M: int) -> dict:
    """Where a PFB's routed-branch attention goes, per source layer.

    weights: (B, heads, H, W*M+1), attention over the keys [R~; E^p] of one PFB, R~ holding the
    W = len(layers) layers' M queries each, in the order of ``layers``; E^p is the last key.
    Returns {"layers": {l: share}, "proprio": share, "total": share}: means over batch, heads
    and Action Queries of the weight summed over each layer's M keys. The shares add up to the
    branch's total (1 for the separate form; its part of the joint softmax for the joint one).
    """
    W = len(layers)
    if weights.dim() != 4 or weights.shape[-1] != W * M + 1:
        raise ValueError(f"weights: expected (B, heads, H, {W}*{M}+1), got {tuple(weights.shape)}")
    per_key = weights.double().mean(dim=(0, 1, 2))  # (W*M+1,)
    per_layer = per_key[:-1].view(W, M).sum(1)  # (W,)
    return {"layers": {int(l): float(v) for l, v in zip(layers, per_layer)},
            "proprio": float(per_key[-1]), "total": float(per_key.sum())}


class ParallelFusionBlock(nn.Module):
    """Eq. 2: X^(i) = PFB_i(X^(i-1); T^(i), R~^(i), E^p): Bridge Attention, then an FFN."""

    def __init__(self, cfg: LiraConfig):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(cfg.decoder_width), nn.LayerNorm(cfg.decoder_width)
        self.bridge = BridgeAttention(cfg)
        self.ffn = MLP(cfg.decoder_width, cfg.decoder_mlp_hidden)

    def forward(self, x, task, cond, task_valid):
        x = x + self.bridge(self.ln1(x), task, cond, task_valid)
        x = x + self.ffn(self.ln2(x))
        return x


class ActionDecoder(nn.Module):
    """Action Queries X^(0) -> L PFBs (Eq. 2) -> output head (Sec. 3.3) -> (B, H, A).

    PFB i gets the depth-aligned task tokens T^(i) and the routed R~^(i) = route_window(R,
    centre, r), with (centre, r) = routing_window(cfg, i). X^(0) has one distinct learnable row
    per chunk step (our choice). VLA-Adapter's head starts from H equal rows (zeros, plus fresh
    noise in training); its original block's attention carries no position, so at inference
    the H predicted actions come out equal (its Pro block's RoPE tells the rows apart).
    The output head is the last line of forward: a LayerNorm, then a linear map d -> A.
    """

    def __init__(self, cfg: LiraConfig):
        super().__init__()
        self.windows = [routing_window(cfg, i) for i in range(cfg.layers)]  # (centre, r) per PFB
        self.use_queries = cfg.condition != "task"
        self.action_queries = nn.Parameter(torch.randn(cfg.chunk, cfg.decoder_width) * 0.02)
        self.proprio = nn.Linear(cfg.proprio_dim, cfg.width)  # phi_p
        self.blocks = nn.ModuleList(ParallelFusionBlock(cfg) for _ in range(cfg.layers))
        self.ln_out = nn.LayerNorm(cfg.decoder_width)
        self.head = nn.Linear(cfg.decoder_width, cfg.action_dim)

    def forward(self, task_feats, query_feats, proprio, task_valid, return_hidden=False):
        # task_feats: L tensors (B, N, D); query_feats: (B, L, M, D); proprio: (B, P), normalised
        # return_hidden: also return the last PFB's normed Action Queries (B, H, d)
        B = proprio.shape[0]
        e_p = self.proprio(proprio)[:, None]  # (B, 1, D)
        x = self.action_queries.expand(B, -1, -1)  # (B, H, d)
        for i, (block, (centre, r)) in enumerate(zip(self.blocks, self.windows)):
            cond = e_p
            if self.use_queries:
                routed = route_window(query_feats, centre, r)  # (B, W*M, D), Eq. 1
                cond = torch.cat([routed, e_p], dim=1)  # (B, W*M+1, D)
            x = block(x, task_feats[i], cond, task_valid)  # Eq. 2: T^(i) stays depth-aligned
        x = self.ln_out(x)  # (B, H, d)
        return (self.head(x), x) if return_hidden else self.head(x)  # (B, H, A)


# ---------------------------------------------------------------------------------------------
# Sec. 3.3, Eq. 3: the L1 chunk loss (copyable: torch only)
# ---------------------------------------------------------------------------------------------

# The output head of Sec. 3.3 ("maps the resulting Action Query features to a continuous action
# chunk of horizon H") is ActionDecoder.ln_out + ActionDecoder.head, the last line of its forward.


def l1_chunk_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 3: E_D[(1/H) sum_h ||a^_{t+h} - a_{t+h}||_1].

    pred, target: (B, H, A). The L1 norm sums over the action dimension A, then the mean runs
    over the H chunk steps and the batch. F.l1_loss, which VLA-Adapter's finetune.py uses (as
    nn.L1Loss), also averages over A: the same minimiser, a loss A times smaller.
    """
    if pred.shape != target.shape or pred.dim() != 3:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)}: expected "
                         f"two (B, H, A) tensors of one shape")
    if pred.numel() == 0:
        raise ValueError(f"pred {tuple(pred.shape)}: empty batch, the mean of Eq. 3 is undefined")
    return (pred - target).abs().sum(dim=-1).mean()


# ---------------------------------------------------------------------------------------------
# The policy: VLM + decoder, normalisation, training and inference
# ---------------------------------------------------------------------------------------------

class LayerwiseLinear(nn.Module):
    """L independent linear maps, one per layer read: (B, L, n_in) -> (B, L, n_out). The probe
    of aux_layers="each", so that no layer's estimate is tied to another's basis."""

    def __init__(self, n_layers: int, n_in: int, n_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(n_layers, n_in, n_out) * 0.02)  # as _init_weights
        self.bias = nn.Parameter(torch.zeros(n_layers, n_out))

    def forward(self, x):
        return torch.einsum("bli,lio->blo", x, self.weight) + self.bias  # (B, L, n_out)


class LiraPolicy(nn.Module):
    """TinyVLM + ActionDecoder, with normalisation statistics stored as buffers.

    batch / obs keys: "agentview", "wrist" uint8 (B, px, px, 3); "proprio" float (B, P); and
    "words" int64 (B, max_words) from ``tokenize`` (or "instruction": list of str). Training
    batches add "actions" (B, H, A) in raw units and, for the auxiliary heads, "aux_target"
    (B, aux_dim) and "scene_target" (B, scene_dim).

    Normalisation (our choice): actions and proprio are z-scored per dimension, (x - mean) / std,
    with the training data's statistics (set_normalization), and Eq. 3 is applied to z-scored
    actions. VLA-Adapter instead maps each dimension's 1st and 99th percentiles, q01 and q99, to
    -1 and 1 and clips outside them (OpenVLA's "bounds_q99", its LIBERO and CALVIN setting), so
    its L1 loss is measured in those units.
    """

    def __init__(self, cfg: LiraConfig):
        super().__init__()
        self.cfg = cfg
        self.vlm = TinyVLM(cfg)
        self.decoder = ActionDecoder(cfg)
        # Auxiliary heads (training signal only, never used to act). aux_head regresses the
        # named cube and the plate (train.py), grounding the instruction, from what
        # cfg.aux_layers names. "each" (the default): every layer's pooled queries R^(l), each
        # with its own linear probe, the L per-layer L1s added, so every layer gets the
        # supervision "last" gives R^(L) and no topology is favoured: a routing changes what
        # reads R^(l), not what supervises it. "last" (R^(L) alone; the routing study's
        # reading) favours the topologies that route R^(L) to more PFBs: LIRA to two, one-to-one
        # to one. The others: "all" (one shared probe on every layer's queries, losses
        # averaged), "task" (the last layer's task tokens, routed alike by every topology),
        # "keypoints" (upstream of the VLM) or "decoder" (the last PFB's Action Queries: one
        # head for every topology, though its loss depends on the routing); README, Results,
        # has what each measured.
        # scene_head regresses every object from the cameras' keypoints: a short gradient path
        # that teaches the stems to find small objects in a few hundred steps (with aux_head
        # alone, 3000 steps located the plate but none of the cubes).
        aux_in = {"keypoints": cfg.n_cameras * cfg.keypoints * 2,
                  "decoder": cfg.decoder_width}.get(cfg.aux_layers, cfg.width)
        if not cfg.aux_dim:
            self.aux_head = None
        elif cfg.aux_layers == "each":
            self.aux_head = LayerwiseLinear(cfg.layers, aux_in, cfg.aux_dim)
        else:
            self.aux_head = nn.Linear(aux_in, cfg.aux_dim)
        self.scene_head = (nn.Linear(cfg.n_cameras * cfg.keypoints * 2, cfg.scene_dim)
                           if cfg.scene_dim else None)
        self.register_buffer("action_mean", torch.zeros(cfg.action_dim))
        self.register_buffer("action_std", torch.ones(cfg.action_dim))
        self.register_buffer("proprio_mean", torch.zeros(cfg.proprio_dim))
        self.register_buffer("proprio_std", torch.ones(cfg.proprio_dim))
        self.register_buffer("aux_mean", torch.zeros(cfg.aux_dim))
        self.register_buffer("aux_std", torch.ones(cfg.aux_dim))
        self.register_buffer("scene_mean", torch.zeros(cfg.scene_dim))
        self.register_buffer("scene_std", torch.ones(cfg.scene_dim))
        self.apply(self._init_weights)
        for cam in self.vlm.cameras:  # FiLM starts as the identity modulation
            if cam.film is not None:
                nn.init.zeros_(cam.film.weight)
                nn.init.zeros_(cam.film.bias)

    @staticmethod
    def _init_weights(m):
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)

    def set_normalization(self, actions, proprio, aux_target=None, scene_target=None):
        """Fit mean/std from training data: actions (..., A), proprio (..., P), and the
        auxiliary targets (..., aux_dim), (..., scene_dim). std is clamped at 1e-2, so a
        constant dimension (e.g. a gripper that never moves) does not blow up."""
        def stats(x, dim):
            x = torch.as_tensor(x, dtype=torch.float32).reshape(-1, dim)
            return x.mean(0), x.std(0).clamp(min=1e-2)
        self.action_mean[:], self.action_std[:] = stats(actions, self.cfg.action_dim)
        self.proprio_mean[:], self.proprio_std[:] = stats(proprio, self.cfg.proprio_dim)
        if aux_target is not None and self.cfg.aux_dim:
            self.aux_mean[:], self.aux_std[:] = stats(aux_target, self.cfg.aux_dim)
        if scene_target is not None and self.cfg.scene_dim:
            self.scene_mean[:], self.scene_std[:] = stats(scene_target, self.cfg.scene_dim)

    def features(self, batch):
        """Run the VLM; return per-layer T^(l) (L tensors (B, N, D)), R (B, L, M, D), the task
        token mask (B, N) and the per-camera keypoints."""
        words = batch["words"] if "words" in batch else tokenize(batch["instruction"],
                                                                  self.cfg.max_words)
        words = words.to(self.action_mean.device)
        hidden, task_valid, keypoints = self.vlm([batch["agentview"], batch["wrist"]], words)
        split = [split_features(h, self.cfg.queries) for h in hidden[1:]]  # drop embeddings
        task_feats = [t for t, _ in split]
        query_feats = torch.stack([r for _, r in split], dim=1)  # (B, L, M, D)
        return task_feats, query_feats, task_valid, keypoints

    def _chunk(self, batch):
        task_feats, query_feats, task_valid, keypoints = self.features(batch)
        proprio = (batch["proprio"] - self.proprio_mean) / self.proprio_std  # (B, P)
        # pred (B, H, A), normalised; hidden (B, H, d): the last PFB's normed Action Queries
        pred, hidden = self.decoder(task_feats, query_feats, proprio, task_valid, True)
        aux_input = self._aux_input(task_feats, query_feats, task_valid, keypoints, hidden)
        return pred, aux_input, keypoints

    def _aux_input(self, task_feats, query_feats, task_valid, keypoints, hidden):
        """What aux_head reads, (B, layers read, D, d or cams*K*2): see LiraConfig.aux_layers."""
        if self.cfg.aux_layers == "decoder":  # the decoder's output, after routing
            return hidden.mean(1, keepdim=True)  # (B, 1, d)
        if self.cfg.aux_layers == "keypoints":  # upstream of the VLM: no topology sees more
            return torch.cat([k.flatten(1) for k in keypoints], dim=1)[:, None]  # (B, 1, cams*K*2)
        if self.cfg.aux_layers == "task":  # masked mean over the last layer's task tokens
            w = task_valid[..., None].float()  # (B, N, 1)
            return ((task_feats[-1] * w).sum(1) / w.sum(1).clamp(min=1))[:, None]  # (B, 1, D)
        read = query_feats if self.cfg.aux_layers in ("all", "each") else query_feats[:, -1:]
        return read.mean(2)  # (B, L or 1, D): each layer's queries pooled

    def forward(self, batch):
        """Training: returns (loss, info). loss = Eq. 3 (+ aux_weight * aux L1 if enabled)."""
        pred, aux_input, keypoints = self._chunk(batch)
        target = (batch["actions"] - self.action_mean) / self.action_std  # (B, H, A)
        action_loss = l1_chunk_loss(pred, target)
        info = {"action_l1": action_loss.item()}
        loss = action_loss
        if self.aux_head is not None and "aux_target" in batch:
            aux = self.aux_head(aux_input)  # (B, layers read, aux_dim): one estimate each
            aux_target = (batch["aux_target"] - self.aux_mean) / self.aux_std  # (B, aux_dim)
            per_read = (aux - aux_target[:, None]).abs().mean(dim=(0, 2))  # (layers read,)
            # every layer read weighs the same: "all" averages them (R^(L) gets 1/L of what
            # "last" gives it), "each" adds them (every layer gets what "last" gives R^(L))
            aux_loss = per_read.sum() if self.cfg.aux_layers == "each" else per_read.mean()
            if self.scene_head is not None and "scene_target" in batch:
                kp = torch.cat([k.flatten(1) for k in keypoints], dim=1)  # (B, cams*K*2)
                scene = self.scene_head(kp)  # (B, scene_dim)
                scene_target = (batch["scene_target"] - self.scene_mean) / self.scene_std
                aux_loss = aux_loss + (scene - scene_target).abs().mean()
            info["aux_l1"] = aux_loss.item()
            loss = loss + self.cfg.aux_weight * aux_loss
        info["loss"] = loss.item()
        return loss, info

    @torch.no_grad()
    def predict_chunk(self, obs) -> torch.Tensor:
        """Inference: obs (batched, see class docstring) -> actions (B, H, A) in raw units."""
        pred, _, _ = self._chunk(obs)
        return pred * self.action_std + self.action_mean

    @torch.no_grad()
    def predict_privileged(self, obs) -> torch.Tensor:
        """The aux head's estimates in raw units (B, layers read, aux_dim): a probe of what the
        features it reads (LiraConfig.aux_layers) locate."""
        _, aux_input, _ = self._chunk(obs)
        aux = self.aux_head(aux_input)
        return aux * self.aux_std + self.aux_mean  # (B, layers read, aux_dim)

    # Checkpoints ------------------------------------------------------------------------------
    def save(self, path: str, extra: dict = None):
        """Weights + config (+ extra, e.g. optimizer state), written to a temp file then renamed."""
        payload = {"format": CHECKPOINT_FORMAT, "config": asdict(self.cfg),
                   "state_dict": self.state_dict(), **(extra or {})}
        save_atomic(payload, path)

    @classmethod
    def load(cls, path: str, cfg: LiraConfig = None, map_location="cpu"):
        """Build a policy from a checkpoint; with cfg given, refuse a checkpoint of another config.
        Returns (policy, payload)."""
        payload = read_checkpoint(path, map_location)
        saved = LiraConfig(**payload["config"])
        if cfg is not None:
            diff = [f"{f.name}: checkpoint {getattr(saved, f.name)!r}, expected "
                    f"{getattr(cfg, f.name)!r}" for f in fields(LiraConfig)
                    if getattr(saved, f.name) != getattr(cfg, f.name)]
            if diff:
                raise ValueError(f"{path}: checkpoint config does not match: " + "; ".join(diff))
        policy = cls(saved)
        try:
            policy.load_state_dict(payload["state_dict"], strict=True)
        except RuntimeError as e:  # written by another version of this file
            first = str(e).strip().splitlines()[-1].strip()
            raise ValueError(f"{path}: weights do not fit this LiraPolicy ({first})") from None
        return policy, payload


# ---------------------------------------------------------------------------------------------
# Infrastructure: tokenizer, checkpoints, and python lira.py
# ---------------------------------------------------------------------------------------------

# A small fixed word-level vocabulary (lower case). Words outside it map to <unk>.
VOCAB = (
    "<pad> <unk> "
    "the a an this that it its of on onto in into to at and then with from over top up down "
    "put place pick lift move set drop grab take bring carry transfer stack leave lay "
    "red green blue yellow orange purple white black gray grey pink brown "
    "cube block box plate dish tray table object one thing item "
    "please could would you can kindly i want need like me robot now carefully gently "
    "left right front back near far big small other first"
).split()
VOCAB_INDEX = {w: k for k, w in enumerate(VOCAB)}  # word -> id, built once


def tokenize(texts: Sequence[str], max_words: int) -> torch.Tensor:
    """Word-level tokenizer over VOCAB: lower case, punctuation dropped, unknown words -> <unk>,
    truncated / padded with <pad> (id 0) to max_words. Returns (B, max_words) int64."""
    out = torch.zeros(len(texts), max_words, dtype=torch.long)
    for b, text in enumerate(texts):
        words = re.findall(r"[a-z]+", text.lower())[:max_words]
        out[b, :len(words)] = torch.tensor([VOCAB_INDEX.get(w, 1) for w in words], dtype=torch.long)
    return out


CHECKPOINT_FORMAT = "lira-policy-v1"


def save_atomic(payload: dict, path: str):
    """torch.save to a temp file in the same directory, then rename: a crash loses nothing.

    Temp files are named ``<name>.<random>.tmp``; a kill -9 mid-save leaves one behind, and
    the next save of the same path removes such leftovers (only those of this name)."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    name = os.path.basename(path)
    for stale in os.listdir(directory):
        if stale.startswith(name + ".") and stale.endswith(".tmp"):
            try:
                os.remove(os.path.join(directory, stale))
            except OSError:
                pass
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=name + ".", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def read_checkpoint(path: str, map_location="cpu") -> dict:
    """torch.load(weights_only=True) with one-line errors for a missing or foreign file."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        raise ValueError(f"{path}: not a lira checkpoint ({type(e).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a lira checkpoint (expected format {CHECKPOINT_FORMAT!r})")
    return payload


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_table(cfg: LiraConfig) -> dict:
    """Parameters per part, counted on the meta device (no memory, works for the paper size)."""
    with torch.device("meta"):
        policy = LiraPolicy(cfg)
    parts = {"vision": policy.vlm.cameras, "words": [policy.vlm.word_embed],
             "LIRA queries": [policy.vlm.query], "VLM layers": policy.vlm.layers,
             "action decoder": [policy.decoder]}
    table = {k: sum(count_parameters(m) for m in v) + (policy.vlm.word_pos.numel()
                                                       if k == "words" else 0)
             for k, v in parts.items()}
    table["aux heads"] = sum(count_parameters(m) for m in (policy.aux_head, policy.scene_head)
                             if m is not None)
    table["total"] = count_parameters(policy)
    return table


def benchmark_decoder(cfg: LiraConfig, batch: int, repeats: int, seed: int = 0) -> float:
    """Median seconds of one decoder forward on random conditioning features (no VLM)."""
    torch.manual_seed(seed)
    dec = ActionDecoder(cfg).eval()
    task = [torch.randn(batch, cfg.n_task, cfg.width) for _ in range(cfg.layers)]
    query = torch.randn(batch, cfg.layers, cfg.queries, cfg.width)
    proprio = torch.randn(batch, cfg.proprio_dim)
    valid = torch.ones(batch, cfg.n_task, dtype=torch.bool)
    times = []
    with torch.inference_mode():
        dec(task, query, proprio, valid)  # warm-up
        for _ in range(repeats):
            t0 = time.perf_counter()
            dec(task, query, proprio, valid)
            times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def _print_routing(label: str, cfg: LiraConfig):
    print(f"\nrouting: {label}")
    print(f"  {'PFB':>4}  {'VLM layers':<14} {'query tokens':>12}  {'keys attended':>13}")
    rows = routing_table(cfg)
    for row in (rows if len(rows) <= 8 else rows[:3] + [None] + rows[-3:]):
        if row is None:
            print(f"  {'...':>4}")
            continue
        i, w, nq, keys = row
        print(f"  {i:>4}  {str(w):<14} {nq:>12}  {keys:>13}")


def _print_proprio_share(cfg: LiraConfig):
    """E^p's share of the routed softmax per topology, at the first, a middle and the last PFB."""
    L = cfg.layers
    cols = sorted({0, L // 2, L - 1})
    print("\n  E^p's share of the routed softmax [R~; E^p] under uniform attention, 1/(W*M+1):")
    print(f"    {'routing':<14}" + "".join(f"{'PFB ' + str(i):>10}" for i in cols))
    for routing in TOPOLOGIES:
        c = LiraConfig(**{**asdict(cfg), "routing": routing})
        share = proprio_share(c)
        label = f"lira r={c.radius}" if routing == "lira" else routing
        print(f"    {label:<14}" + "".join(f"{share[i]:>10.4f}" for i in cols))


def _report(name: str, cfg: LiraConfig, batch: int, repeats: int):
    print(f"\n=== preset {name}: D={cfg.width} L={cfg.layers} M={cfg.queries} N={cfg.n_task} "
          f"H={cfg.chunk} A={cfg.action_dim} d={cfg.decoder_width} ===")
    base = LiraConfig(**{**asdict(cfg), "routing": "one-to-one"})
    last = LiraConfig(**{**asdict(cfg), "routing": "last-layer"})
    for label, c in (("one-to-one (VLA-Adapter)", base), (f"lira r={cfg.radius}", cfg),
                     ("last-layer (the query-budget control)", last)):
        _print_routing(label, c)
    _print_proprio_share(cfg)
    params = {label: parameter_table(c) for label, c in (("one-to-one", base), ("lira", cfg))}
    print(f"\n  {'parameters':<16} {'one-to-one':>14} {'lira':>14}")
    for part in params["lira"]:
        print(f"  {part:<16} {params['one-to-one'][part]:>14,} {params['lira'][part]:>14,}")
    keys_base = sum(r[3] for r in routing_table(base))
    keys_lira = sum(r[3] for r in routing_table(cfg))
    t_base = benchmark_decoder(base, batch, repeats)
    t_lira = benchmark_decoder(cfg, batch, repeats)
    print(f"\n  decoder forward, batch {batch}, median of {repeats} "
          f"(threads={torch.get_num_threads()}):")
    print(f"    one-to-one {t_base * 1e3:9.2f} ms   lira {t_lira * 1e3:9.2f} ms   "
          f"ratio {t_lira / t_base:.3f}   key-count ratio {keys_lira / keys_base:.3f}")
    return {"params": params, "t_base": t_base, "t_lira": t_lira,
            "key_ratio": keys_lira / keys_base}


def main():
    import argparse
    p = argparse.ArgumentParser(description="LIRA routing tables, E^p shares, parameters, "
                                            "decoder timing")
    p.add_argument("--repeats", type=int, default=21, help="timed decoder forwards per setting")
    p.add_argument("--batch", type=int, default=None,
                   help="batch of the timed forward (default: tiny 32, its training batch; "
                        "paper 8)")
    p.add_argument("--preset", choices=["tiny", "paper", "both"], default="both")
    args = p.parse_args()
    if args.preset in ("tiny", "both"):
        _report("tiny", LiraConfig.tiny(), args.batch or 32, args.repeats)
    if args.preset in ("paper", "both"):
        _report("paper", LiraConfig.paper(), args.batch or 8, max(3, args.repeats // 4))


if __name__ == "__main__":
    main()
