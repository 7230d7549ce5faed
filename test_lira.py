"""Tests for lira.py (the model), sim.py (the task), train.py (the loop), pretrain.py (the VLM
stand-in's pretraining) and study.py (the study, the suite, the attention probe, the profiler,
the flag reference), in that order, each file's tests in the order of its code.
Run: python -m pytest -q"""

import argparse
import contextlib
import csv
import dataclasses
import errno
import inspect
import json
import multiprocessing
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

import lira
import plumbing
import pretrain
import sim
import study
import train
from lira import LiraConfig, LiraPolicy, l1_chunk_loss, route_window

ROOT = os.path.dirname(os.path.abspath(__file__))

# ---------------------------------------------------------------------------------------------
# Shared helpers: the small model, a fake batch, processes that are signalled or gone
# ---------------------------------------------------------------------------------------------

# The models here are tiny: one thread is faster for them than two, and immune to the spin-wait
# slowdown of two threads on a busy 2-core machine. Subprocess tests set their own.
torch.set_num_threads(1)

# The small model of the tests that train or evaluate: a quarter of the tiny preset's pixels,
# half its widths, 4 keypoints. Written once; SMALL_FLAGS spells it for train.py.
SMALL = dict(image_size=32, width=32, heads=2, mlp_hidden=64, decoder_width=32, decoder_heads=2,
             decoder_mlp_hidden=64, keypoints=4)


def make_cfg(**kw):
    return LiraConfig.tiny(**kw)


def small_cfg(**kw):
    return LiraConfig.tiny(**{**SMALL, **kw})


def make_policy(cfg):
    return LiraPolicy(cfg)


def fake_batch(cfg, B, seed=0):
    g = torch.Generator().manual_seed(seed)
    S = cfg.image_size
    colors = ["red", "green", "blue"]
    return {
        "agentview": torch.randint(0, 256, (B, S, S, 3), generator=g, dtype=torch.uint8),
        "wrist": torch.randint(0, 256, (B, S, S, 3), generator=g, dtype=torch.uint8),
        "instruction": [f"put the {colors[b % 3]} cube on the plate" for b in range(B)],
        "proprio": torch.randn(B, cfg.proprio_dim, generator=g),
        "actions": torch.randn(B, cfg.chunk, cfg.action_dim, generator=g),
    }


def dead_pid() -> int:
    """The PID of a process that has exited and been reaped: no process holds it now."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _default_sigint():
    """In the child before exec: a shell's background job inherits SIGINT ignored, and Python
    then never raises KeyboardInterrupt, so the test would wait on a child that cannot hear it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def interrupt_when(cmd, marker, sig, meanwhile=None, timeout=90):
    """Run cmd in a process group of its own. Once a line of its stdout shows marker (a
    substring, or a predicate of the line): the phase the signal is meant for has started, call
    meanwhile(proc) if given, then send sig to the whole group, as a terminal's Ctrl-C or a
    scheduler's SIGTERM does. Returns (exit code, stdout, stderr) once every process of the
    group is gone; fails if the marker never shows or a process (a demo worker) outlives it."""
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, preexec_fn=_default_sigint)
    lines, err = queue.Queue(), []
    readers = [threading.Thread(target=lambda: [*map(lines.put, proc.stdout), lines.put(None)]),
               threading.Thread(target=lambda: err.extend(proc.stderr))]
    for t in readers:
        t.start()
    out = []
    try:
        deadline = time.monotonic() + timeout
        seen = marker if callable(marker) else lambda line: marker in line
        while not out or not seen(out[-1]):
            try:
                line = lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                line = None
            if line is None:
                pytest.fail(f"{marker!r} never showed (exit {proc.poll()}): "
                            f"{''.join(out)[-1500:]} {''.join(err)[-1500:]}")
            out.append(line)
        if meanwhile is not None:
            meanwhile(proc)
        os.killpg(proc.pid, sig)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:  # say where it hung, then the finally kills it
            pytest.fail(f"still running 60 s after {sig!r}: {''.join(out)[-1500:]} "
                        f"{''.join(err)[-1500:]}")
        deadline = time.monotonic() + 10
        while True:  # orphaned workers would keep the group alive
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                break
            if time.monotonic() > deadline:
                pytest.fail(f"a process of the group outlived {proc.pid} after {sig!r}")
            time.sleep(0.05)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        for t in readers:
            t.join(timeout=10)
    while (line := lines.get(timeout=10)) is not None:
        out.append(line)
    return proc.returncode, "".join(out), "".join(err)


# =============================================================================================
# lira.py
# =============================================================================================

# ---------------------------------------------------------------------------------------------
# Configuration and the presets
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kw,needle", [
    ({"routing": "diagonal"}, "routing"),
    ({"radius": -1}, "radius"),
    ({"patch_size": 15}, "patch_size"),
    ({"width": 62}, "heads=4: expected a divisor of width"),
    ({"decoder_heads": 3}, "decoder_heads=3: expected a divisor of decoder_width"),
    ({"bridge": "fused"}, "bridge"),
])
def test_config_validation(kw, needle):
    with pytest.raises(ValueError, match=needle):
        LiraConfig.tiny(**kw)


def test_paper_sized_preset_shapes():
    cfg = LiraConfig.paper_sized()
    assert (cfg.width, cfg.layers, cfg.queries, cfg.chunk, cfg.action_dim, cfg.proprio_dim) == (
        896, 24, 64, 8, 7, 8)
    assert cfg.image_size == 224
    with torch.device("meta"):
        policy = make_policy(cfg)
        B = 2
        task = [torch.empty(B, cfg.n_task, cfg.width) for _ in range(cfg.layers)]
        query = torch.empty(B, cfg.layers, cfg.queries, cfg.width)
        out = policy.decoder(task, query, torch.empty(B, cfg.proprio_dim),
                             torch.ones(B, cfg.n_task, dtype=torch.bool))
    assert out.shape == (B, cfg.chunk, cfg.action_dim)
    rows = lira.routing_table(cfg)
    assert rows[0][2] == 2 * 64 and rows[5][2] == 3 * 64 and rows[-1][2] == 2 * 64
    # the shape trace in lira.py's module docstring
    assert cfg.n_task == 2 * 16 ** 2 + 32 == 544
    assert [(rows[i][1], rows[i][3]) for i in (0, 5, 23)] == [
        ([0, 1], 8 + 128 + 1 + 544), ([4, 5, 6], 8 + 192 + 1 + 544), ([22, 23], 8 + 128 + 1 + 544)]


# ---------------------------------------------------------------------------------------------
# Sec. 3.1: the VLM, split_features, gather_queries (the HF recipe: select the query positions
# by mask, not by h[:, -M:])
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("words_first", [False, True])
def test_word_order_decides_whether_camera_tokens_see_the_instruction(words_first):
    """Causal attention: camera tokens see the words only when the words come first; the
    queries (last) see them either way; an empty instruction gives finite features."""
    torch.manual_seed(0)
    cfg = small_cfg(film=False, words_first=words_first)
    vlm = lira.TinyVLM(cfg).eval()
    img = torch.randint(0, 255, (1, 32, 32, 3), dtype=torch.uint8)
    a = lira.tokenize(["put the red cube on the plate"], cfg.max_words)
    b = lira.tokenize(["put the blue cube on the plate"], cfg.max_words)
    with torch.no_grad():
        (ha, va, _), (hb, _, _) = vlm([img, img], a), vlm([img, img], b)
        h0, _, _ = vlm([img, img], lira.tokenize([""], cfg.max_words))
    n_cam = 2 * (cfg.grid ** 2 + cfg.keypoints)
    cams = slice(cfg.max_words, cfg.n_task) if words_first else slice(0, n_cam)
    moved = (ha[-1][:, cams] - hb[-1][:, cams]).abs().max().item()
    assert (moved > 1e-4) == words_first, moved
    assert (ha[-1][:, -cfg.queries:] - hb[-1][:, -cfg.queries:]).abs().max() > 1e-4
    assert va.shape == (1, cfg.n_task) and int(va.sum()) == n_cam + 7
    assert all(torch.isfinite(h).all() for h in h0)


def test_film_reads_the_words_mean_or_an_order_aware_attention_pooled_sum():
    """film_words="mean": the same summary for the two orders of two cubes; "attention" (u = 0)
    starts as the mean, and once u moves tells the orders apart; empty texts stay finite."""
    texts = ["put the red cube on the plate, then the blue cube",
             "put the blue cube on the plate, then the red cube", ""]
    summaries = {}
    for form in lira.FILM_WORDS:
        torch.manual_seed(0)  # the same word embeddings for both forms
        vlm = lira.TinyVLM(small_cfg(film_words=form))
        words = lira.tokenize(texts, vlm.cfg.max_words)
        w, valid = vlm.word_embed(words), words != 0
        with torch.no_grad():
            summaries[form] = vlm.word_summary(w, valid)
            if form == "attention":
                assert torch.allclose(summaries[form], summaries["mean"], atol=1e-6)
                vlm.film_query.normal_()
                summaries[form] = vlm.word_summary(w, valid)
        assert torch.isfinite(summaries[form]).all()
    assert torch.allclose(summaries["mean"][0], summaries["mean"][1], atol=1e-6)
    assert (summaries["attention"][0] - summaries["attention"][1]).abs().max() > 1e-3
    assert lira.TinyVLM(small_cfg()).film_query is None  # the default adds no parameter


def test_split_features_splits_off_the_last_M_and_refuses_M_outside_the_sequence():
    h = torch.randn(2, 5, 3)  # (B, N+M, D): S = 5
    task, queries = lira.split_features(h, 2)
    assert torch.equal(task, h[:, :3]) and torch.equal(queries, h[:, 3:])
    for M in (0, -1, 5, 6, True, 2.0):  # M = 0 would return no task tokens and every position
        with pytest.raises(ValueError, match="M="):
            lira.split_features(h, M)


def test_gather_queries_on_a_right_padded_hf_batch():
    """HF-shaped tensors: L+1 hidden states, index 0 = embeddings. Sample 0 has 5 task tokens,
    its M=2 queries at 5-6, a stop token at 7 and padding after; sample 1 is shorter: 3 task
    tokens, queries at 3-4, a stop token at 5, then right padding."""
    L, M, D, S = 4, 2, 3, 10
    positions = [[5, 6], [3, 4]]
    g = torch.Generator().manual_seed(0)
    hidden = tuple(torch.randn(2, S, D, generator=g) for _ in range(L + 1))
    query_mask = torch.zeros(2, S, dtype=torch.bool)
    for b, pos in enumerate(positions):
        query_mask[b, pos] = True
    R = lira.gather_queries(hidden, query_mask)
    assert R.shape == (2, L, M, D)
    for b, pos in enumerate(positions):
        for layer in range(L):
            assert torch.equal(R[b, layer], hidden[layer + 1][b, pos]), (b, layer)
    naive = torch.stack([h[:, -M:] for h in hidden[1:]], dim=1)
    assert not torch.equal(naive, R)  # the last M positions are padding here
    for i in range(L):
        routed = route_window(R, i, 1)  # (2, W*M, D)
        for b, pos in enumerate(positions):
            expect = torch.cat([hidden[layer + 1][b, pos] for layer in brute_window(i, 1, L)])
            assert torch.equal(routed[b], expect), (i, b)


def test_gather_queries_rejects_bad_masks():
    hidden = tuple(torch.zeros(2, 6, 3) for _ in range(3))
    uneven = torch.zeros(2, 6, dtype=torch.bool)
    uneven[0, 1:3], uneven[1, 2] = True, True
    for mask, needle in ((uneven, "same number"), (uneven.long(), "bool"),
                         (torch.zeros(2, 6, dtype=torch.bool), "same number"),
                         (torch.ones(2, 5, dtype=torch.bool), "query_mask")):
        with pytest.raises(ValueError, match=needle):
            lira.gather_queries(hidden, mask)
    with pytest.raises(ValueError, match="hidden_states"):
        lira.gather_queries(hidden[:1], torch.ones(2, 6, dtype=torch.bool))


def test_gather_queries_agrees_with_split_features_on_tiny_vlm():
    """TinyVLM puts the queries last with nothing after them, so both selections agree there."""
    cfg = make_cfg()
    policy = make_policy(cfg).eval()
    batch = fake_batch(cfg, 2)
    with torch.no_grad():
        _, query_feats, _, _ = policy.features(batch)
        words = lira.tokenize(batch["instruction"], cfg.max_words)
        hidden, _, _ = policy.vlm([batch["agentview"], batch["wrist"]], words)
    mask = torch.zeros(2, hidden[0].shape[1], dtype=torch.bool)
    mask[:, -cfg.queries:] = True
    assert torch.equal(lira.gather_queries(hidden, mask), query_feats)


# ---------------------------------------------------------------------------------------------
# Sec. 3.2, Eq. 1: route_window
# ---------------------------------------------------------------------------------------------

def brute_window(i, r, L):
    return [l for l in range(L) if abs(l - i) <= r]


def window_layers(i, r, L):
    """The layers route_window picks: each 'feature' is its own layer index."""
    return route_window(torch.arange(L).view(1, L, 1, 1), i, r).flatten().tolist()


@pytest.mark.parametrize("L", range(1, 9))
@pytest.mark.parametrize("r", range(0, 5))
def test_route_window_matches_brute_force_oracle(L, r):
    for i in range(L):
        got = window_layers(i, r, L)
        assert got == brute_window(i, r, L), (i, r, L, got)


def test_window_sizes():
    L = 8
    assert [len(window_layers(i, 1, L)) for i in range(L)] == [2, 3, 3, 3, 3, 3, 3, 2]
    assert all(window_layers(i, 0, L) == [i] for i in range(L))
    for r in (L - 1, L, L + 3):
        assert all(window_layers(i, r, L) == list(range(L)) for i in range(L))


def test_off_centre_windows_are_clipped_not_shifted():
    assert [window_layers(i, (0, 1), 4) for i in range(4)] == [[0, 1], [1, 2], [2, 3], [3]]
    assert [window_layers(i, (1, 2), 4) for i in range(4)] == [
        [0, 1, 2], [0, 1, 2, 3], [1, 2, 3], [2, 3]]


def test_route_window_view_and_sequence_form():
    B, L, M, D = 2, 5, 3, 4
    x = torch.randn(B, L, M, D)
    for i in range(L):
        for r in range(0, 4):
            out = route_window(x, i, r)
            w = brute_window(i, r, L)
            assert out.shape == (B, len(w) * M, D)
            assert out.untyped_storage().data_ptr() == x.untyped_storage().data_ptr()
            assert torch.equal(out, route_window([x[:, l] for l in range(L)], i, r))
            ref = torch.cat([x[:, l] for l in w], dim=1)  # ascending layer order
            assert torch.equal(out, ref)
    # a view: writing through it changes the input
    out = route_window(x, 2, 1)
    out[0, 0, 0] = 123.0
    assert x[0, 1, 0, 0] == 123.0


@pytest.mark.parametrize("args,needle", [
    ((torch.randn(2, 3, 4, 5), 0, -1), "r="),
    ((torch.randn(2, 3, 4, 5), 3, 1), "i="),
    ((torch.randn(2, 3, 4, 5), -1, 1), "i="),
    ((torch.randn(3, 4, 5), 0, 1), "layers"),
    (([torch.randn(2, 4, 5), torch.randn(2, 3, 5)], 0, 1), "shape"),
    (([torch.randn(2, 4, 5, 1)], 0, 1), "layers"),
    (([], 0, 1), "layers"),
])
def test_route_window_rejects_bad_arguments(args, needle):
    with pytest.raises(ValueError, match=needle):
        route_window(*args)


# ---------------------------------------------------------------------------------------------
# Sec. 3.2: routing_table, the topologies, E^p's share of the routed softmax
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("routing,expect", [
    ("one-to-one", [1, 1, 1, 1]),
    ("lira", [2, 3, 3, 2]),
    ("two-layer", [2, 2, 2, 1]),
    ("four-layer", [3, 4, 3, 2]),
    ("global", [4, 4, 4, 4]),
    ("last-layer", [1, 1, 1, 1]),
])
def test_token_counts_per_topology(routing, expect):
    cfg = make_cfg(routing=routing)
    M = cfg.queries
    rows = lira.routing_table(cfg)
    assert [nq for _, _, nq, _ in rows] == [w * M for w in expect], rows
    # keys a PFB attends: H self + routed queries + 1 proprio + N task tokens
    assert [k for *_, k in rows] == [cfg.chunk + w * M + 1 + cfg.n_task for w in expect]


def test_last_layer_topology():
    """Every PFB gets R^(L) (0-based layer L-1): M query tokens, the same parameters as lira."""
    cfg = make_cfg(routing="last-layer")
    L, M = cfg.layers, cfg.queries
    assert [lira.routing_table(cfg)[i][1] for i in range(L)] == [[L - 1]] * L
    assert [nq for _, _, nq, _ in lira.routing_table(cfg)] == [M] * L
    dec = lira.ActionDecoder(cfg, lira.routing_windows(cfg)).eval()
    seen = []
    for block in dec.blocks:
        block.bridge.ln_query.register_forward_hook(lambda m, inp, out: seen.append(inp[0]))
    task, query, proprio, valid = random_decoder_inputs(cfg)
    with torch.no_grad():
        dec(task, query, proprio, valid)
    assert [c.shape[1] for c in seen] == [M + 1] * L
    assert all(torch.equal(c[:, :M], query[:, L - 1]) for c in seen)
    shapes = {k: v.shape for k, v in make_policy(cfg).state_dict().items()}
    assert shapes == {k: v.shape for k, v in make_policy(make_cfg()).state_dict().items()}


def test_proprio_share_paper_size():
    """1/(W*M+1), the numbers python lira.py prints: 0.0154, 0.0052, 0.0007 at the paper size."""
    share = {r: lira.proprio_share(LiraConfig.paper_sized(routing=r)) for r in lira.ROUTINGS}
    assert [round(share[r][12], 4) for r in ("one-to-one", "lira", "global")] == [
        0.0154, 0.0052, 0.0007], share
    assert share["lira"][0] == share["lira"][23] == 1 / 129
    assert share["last-layer"] == [1 / 65] * 24


# ---------------------------------------------------------------------------------------------
# Sec. 3.2: Bridge Attention against a hand-written reference, the gate
# ---------------------------------------------------------------------------------------------

def bridge_inputs(cfg, seed=0):
    g = torch.Generator().manual_seed(seed)
    B, N, C = 2, 6, 2 * cfg.queries + 1
    x = torch.randn(B, cfg.chunk, cfg.decoder_width, generator=g)
    task = torch.randn(B, N, cfg.width, generator=g)
    cond = torch.randn(B, C, cfg.width, generator=g)
    valid = torch.ones(B, N, dtype=torch.bool)
    valid[0, -2:] = False  # two padded words in sample 0
    valid[1, 0] = False
    return x, task, cond, valid


def bridge_reference(bridge, x, task, cond, valid, form):
    """Bridge Attention written out: explicit projections, logits and softmaxes. Returns the
    output (B, H, d) and the attention over the routed keys [R~; E^p] (B, heads, H, C)."""
    B, H, d = x.shape
    nh, hs = bridge.heads, d // bridge.heads

    def linear(layer, t):
        return t @ layer.weight.T + layer.bias

    def heads(t):  # (B, S, d) -> (B, nh, S, hs)
        return t.reshape(B, t.shape[1], nh, hs).permute(0, 2, 1, 3)

    def softmax(z):
        e = (z - z.max(-1, keepdim=True).values).exp()
        return e / e.sum(-1, keepdim=True)

    q = heads(linear(bridge.q, x))
    k_s, v_s = (heads(t) for t in linear(bridge.kv_self, x).split(d, -1))
    k_c, v_c = (heads(t) for t in linear(bridge.kv_query, bridge.ln_query(cond)).split(d, -1))
    k_t, v_t = (heads(t) for t in linear(bridge.kv_task, bridge.ln_task(task)).split(d, -1))
    g = torch.tanh(bridge.gate)
    logits = lambda k: torch.einsum("bhqc,bhkc->bhqk", q, k) / hs ** 0.5  # noqa: E731
    pad = ~valid[:, None, None, :]  # (B, 1, 1, N)
    C = cond.shape[1]
    if form == "joint":
        task_logits = (g * logits(k_t)).masked_fill(pad, float("-inf"))
        w = softmax(torch.cat([logits(k_s), logits(k_c), task_logits], -1))
        y, routed = w @ torch.cat([v_s, v_c, v_t], 2), w[..., H:H + C]
    else:
        routed = softmax(logits(k_c))
        y = (softmax(logits(k_s)) @ v_s + routed @ v_c
             + g * softmax(logits(k_t).masked_fill(pad, float("-inf"))) @ v_t)
    return linear(bridge.proj, y.permute(0, 2, 1, 3).reshape(B, H, d)), routed


def test_bridge_forms_have_the_same_parameters():
    sep, joint = make_policy(make_cfg(bridge="separate")), make_policy(make_cfg(bridge="joint"))
    assert lira.count_parameters(sep) == lira.count_parameters(joint)
    assert {k: v.shape for k, v in sep.state_dict().items()} == {
        k: v.shape for k, v in joint.state_dict().items()}
    joint.load_state_dict(sep.state_dict(), strict=True)


@pytest.mark.parametrize("form", ["separate", "joint"])
def test_bridge_matches_hand_written_reference(form):
    """joint: one softmax over [X; R~; E^p; T] with the task logits times tanh(g);
    separate: three softmaxes, tanh(g) times the task output. Padded task tokens masked."""
    cfg = make_cfg(bridge=form)
    torch.manual_seed(0)
    bridge = lira.BridgeAttention(cfg)
    with torch.no_grad():
        bridge.gate.fill_(0.8)
    inputs = bridge_inputs(cfg)
    with torch.no_grad():
        got, (ref, _) = bridge(*inputs), bridge_reference(bridge, *inputs, form)
        other, _ = bridge_reference(bridge, *inputs, "joint" if form == "separate" else "separate")
    assert (got - other).abs().max() > 1e-3  # the two forms do differ: the test can fail
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)


def test_gate_at_init_separate_ignores_task_tokens_joint_does_not():
    for form, ignores in (("separate", True), ("joint", False)):
        torch.manual_seed(0)
        bridge = lira.BridgeAttention(make_cfg(bridge=form))
        assert bridge.gate.item() == 0.0
        x, task, cond, valid = bridge_inputs(make_cfg())
        other_task = task + torch.randn_like(task)
        with torch.no_grad():
            a, b = bridge(x, task, cond, valid), bridge(x, other_task, cond, valid)
        assert torch.equal(a, b) == ignores, (form, (a - b).abs().max().item())


def test_proprio_share_is_what_uniform_attention_gives():
    """With all routed logits equal (q = 0), the separate form's routed softmax gives E^p
    exactly proprio_share: the printed number describes the module, not just a formula."""
    cfg = make_cfg()
    bridge = lira.BridgeAttention(cfg)
    with torch.no_grad():
        bridge.q.weight.zero_()
        bridge.q.bias.zero_()
    W, M = 3, cfg.queries
    x, task, cond = torch.randn(2, cfg.chunk, cfg.decoder_width), torch.randn(2, 5, cfg.width), \
        torch.randn(2, W * M + 1, cfg.width)
    with torch.no_grad():
        weights = study.routed_weights(bridge, x, task, cond, torch.ones(2, 5, dtype=torch.bool))
    mass = study.attention_mass(weights, [0, 1, 2], M)
    assert mass["proprio"] == pytest.approx(lira.proprio_share(cfg)[1]), mass
    assert mass["proprio"] == pytest.approx(1 / (W * M + 1))


# ---------------------------------------------------------------------------------------------
# Sec. 3.2, Eq. 2: the Parallel Fusion Blocks and the decoder
# ---------------------------------------------------------------------------------------------

def random_decoder_inputs(cfg, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    task = [torch.randn(B, cfg.n_task, cfg.width, generator=g) for _ in range(cfg.layers)]
    query = torch.randn(B, cfg.layers, cfg.queries, cfg.width, generator=g)
    proprio = torch.randn(B, cfg.proprio_dim, generator=g)
    valid = torch.ones(B, cfg.n_task, dtype=torch.bool)
    valid[0, -3:] = False  # padded words
    return task, query, proprio, valid


def open_gates(decoder, value=0.5):
    with torch.no_grad():
        for block in decoder.blocks:
            block.bridge.gate.fill_(value)
    return decoder


def test_decoder_receives_routed_tokens():
    """What a PFB actually gets: 3M query tokens plus the proprio token inside, 2M at the ends."""
    cfg = make_cfg()
    policy = make_policy(cfg)
    seen = []
    for block in policy.decoder.blocks:
        block.bridge.kv_query.register_forward_hook(lambda m, inp, out: seen.append(inp[0].shape[1]))
    policy.predict_chunk(fake_batch(cfg, 2))
    M = cfg.queries
    assert seen == [2 * M + 1, 3 * M + 1, 3 * M + 1, 2 * M + 1], seen


def test_r0_is_vla_adapter_mapping():
    """r = 0: PFB i is conditioned on hidden_states[i + 1] (HF convention, index 0 = embeddings)."""
    cfg = make_cfg(routing="lira", radius=0)
    policy = make_policy(cfg).eval()
    batch = fake_batch(cfg, 2)
    words = lira.tokenize(batch["instruction"], cfg.max_words)
    hidden, _, _ = policy.vlm([batch["agentview"], batch["wrist"]], words)
    got = []
    for block in policy.decoder.blocks:
        block.bridge.kv_query.register_forward_hook(lambda m, inp, out: got.append(inp[0]))
        block.bridge.kv_task.register_forward_hook(lambda m, inp, out: got.append(inp[0]))
    policy.predict_chunk(batch)
    M = cfg.queries
    for i in range(cfg.layers):
        cond, task = got[2 * i], got[2 * i + 1]
        ln_q, ln_t = policy.decoder.blocks[i].bridge.ln_query, policy.decoder.blocks[i].bridge.ln_task
        torch.testing.assert_close(cond[:, :M], ln_q(hidden[i + 1][:, -M:]))
        torch.testing.assert_close(task, ln_t(hidden[i + 1][:, :-M]))


@pytest.mark.parametrize("bridge", ["separate", "joint"])
def test_routed_layer_order_does_not_matter(bridge, monkeypatch):
    """Eq. 1's ascending order has no effect: the routed keys carry no position."""
    cfg = make_cfg(bridge=bridge)
    torch.manual_seed(0)
    dec = open_gates(lira.ActionDecoder(cfg, lira.routing_windows(cfg)).eval())
    inputs = random_decoder_inputs(cfg)
    with torch.no_grad():
        ascending = dec(*inputs)
    route_window, calls = lira.route_window, []

    def descending(layers, i, r=1):  # the same window, its layers in descending order
        out = route_window(layers, i, r)  # (B, W*M, D)
        B, WM, D = out.shape
        M = layers.shape[2]
        flipped = out.view(B, WM // M, M, D).flip(1).reshape(B, WM, D)
        calls.append(not torch.equal(flipped, out))
        return flipped

    monkeypatch.setattr(lira, "route_window", descending)
    with torch.no_grad():
        reversed_ = dec(*inputs)
    assert len(calls) == cfg.layers and all(calls), calls  # every window was really reversed
    diff = (ascending - reversed_).abs().max().item()
    assert diff < 1e-5, diff


def test_action_queries_distinct_and_chunk_varies():
    """X^(0) is all that tells the H chunk steps apart: its distinct rows give actions that
    differ by far more than float noise, and rows made equal give equal actions."""
    cfg = make_cfg()
    torch.manual_seed(0)
    policy = make_policy(cfg).eval()
    batch = fake_batch(cfg, 2)
    out = policy.predict_chunk(batch)
    assert out.shape == (2, cfg.chunk, cfg.action_dim)
    gaps = [(out[:, 0] - out[:, h]).abs().max().item() for h in range(1, cfg.chunk)]
    assert min(gaps) > 1e-2, gaps
    with torch.no_grad():
        policy.decoder.action_queries[1:] = policy.decoder.action_queries[0]
    same = policy.predict_chunk(batch)
    spread = (same - same[:, :1]).abs().max().item()
    assert spread < 1e-5, spread


# ---------------------------------------------------------------------------------------------
# Sec. 3.3, Eq. 3: the L1 chunk loss, and the copyable core
# ---------------------------------------------------------------------------------------------

def test_l1_chunk_loss_oracle_sees_every_axis():
    """Eq. 3 by hand on B=3, H=4, A=2, with signs mixed inside each action. d = pred - target:
        b0: [1,-2] [0,3] [-1,1] [2,0]   per-step L1 3, 3, 2, 2  -> 10
        b1: [0,0]  [1,1] [-3,0] [0,-1]  per-step L1 0, 2, 3, 1  -> 6
        b2: [2,2] [-1,0] [0,0]  [4,-4]  per-step L1 4, 1, 0, 8  -> 13
    Eq. 3 = (10 + 6 + 13) / (B*H = 12) = 29/12. The slips give other numbers: a mean over A too
    (F.l1_loss) 29/24; summing H instead of A 29/6; summing B 29/8; |sum over A| 17/12."""
    d = torch.tensor([[[1, -2], [0, 3], [-1, 1], [2, 0]],
                      [[0, 0], [1, 1], [-3, 0], [0, -1]],
                      [[2, 2], [-1, 0], [0, 0], [4, -4]]], dtype=torch.float64)
    b, h, a = torch.meshgrid(torch.arange(3), torch.arange(4), torch.arange(2), indexing="ij")
    target = (0.5 * (b - h) + a).double()  # non-zero, varies along every axis
    loss = l1_chunk_loss(target + d, target)
    assert loss.item() == pytest.approx(29 / 12, abs=1e-12), loss.item()
    assert l1_chunk_loss(target, target + d).item() == pytest.approx(29 / 12, abs=1e-12)
    with pytest.raises(ValueError, match="pred"):
        l1_chunk_loss(target, target[:, :1])


def test_copyable_core_runs_with_torch_alone():
    """route_window, gather_queries and l1_chunk_loss, pasted alone under `import torch`."""
    namespace = {"torch": torch}
    for fn in (route_window, lira.gather_queries, l1_chunk_loss):
        exec(inspect.getsource(fn), namespace)
    x = torch.randn(2, 5, 3, 4)
    assert torch.equal(namespace["route_window"](x, 2, 1), route_window(x, 2, 1))
    hidden, mask = tuple(torch.randn(2, 6, 4) for _ in range(3)), torch.zeros(2, 6, dtype=torch.bool)
    mask[:, 1:3] = True
    assert torch.equal(namespace["gather_queries"](hidden, mask), lira.gather_queries(hidden, mask))
    a, b = torch.randn(2, 3, 4), torch.randn(2, 3, 4)
    assert torch.equal(namespace["l1_chunk_loss"](a, b), l1_chunk_loss(a, b))
    with pytest.raises(ValueError, match="i="):
        namespace["route_window"](x, 1.0, 1)


# ---------------------------------------------------------------------------------------------
# The policy: gradients, overfitting one batch, the seed
# ---------------------------------------------------------------------------------------------

def test_gradients_reach_every_parameter():
    cfg = make_cfg()
    torch.manual_seed(0)
    policy = make_policy(cfg)
    # The gate starts at 0 and FiLM at zero, which blocks the gradient of what lies behind them;
    # open them so that every parameter's path is exercised.
    with torch.no_grad():
        for b in policy.decoder.blocks:
            b.bridge.gate.fill_(0.5)
        for cam in policy.vlm.cameras:
            cam.film.weight.normal_(std=0.1)
    loss, _ = policy(fake_batch(cfg, 4))
    loss.backward()
    missing = [n for n, p in policy.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not missing, missing


def test_gate_gets_gradient_at_init():
    cfg = make_cfg()
    torch.manual_seed(0)
    policy = make_policy(cfg)
    loss, _ = policy(fake_batch(cfg, 4))
    loss.backward()
    grads = [b.bridge.gate.grad.abs().item() for b in policy.decoder.blocks]
    assert min(grads) > 1e-6, grads


def test_train_step_is_the_plain_pytorch_step_bit_for_bit():
    """train_step's one gradient buffer (plumbing.zeroed_grads) and its clipping over the trained
    parameters found once per optimizer give, step after step, the floats of the plain loop:
    zero_grad, backward, clip_grad_norm_(model.parameters()), step; the clip acts (norm > 0.01)."""
    cfg, tcfg = small_cfg(), train.TrainConfig(grad_clip=0.01)
    runs = []
    for plain in (True, False):
        torch.manual_seed(0)
        policy = make_policy(cfg)
        for p in policy.vlm.parameters():
            p.requires_grad_(False)  # a frozen part: no gradient, no slot in the buffer
        opt = train.make_optimizer(policy, tcfg, torch.device("cpu"))
        for step in range(10):
            batch = fake_batch(cfg, 4, seed=step)
            if plain:
                loss, _ = policy(batch)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                assert torch.nn.utils.clip_grad_norm_(policy.parameters(), tcfg.grad_clip) > 0.01
                opt.step()
            else:
                train.train_step(policy, opt, batch, tcfg.lr, tcfg)
                grads = policy.decoder.head.weight.grad._base
                assert all(p.grad is None or p.grad._base is grads for p in policy.parameters())
        runs.append([p.detach().clone() for p in policy.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(*runs))


def overfit(cfg, steps, seed=0):
    torch.manual_seed(seed)
    policy = make_policy(cfg)
    batch = fake_batch(cfg, 4)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3, weight_decay=0.0)
    losses = []
    for _ in range(steps):
        loss, info = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(info["loss"])
    return losses


def test_overfit_one_batch_and_determinism():
    cfg = make_cfg(image_size=32, layers=2)  # small, so that it runs in seconds
    losses = overfit(cfg, 200)
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])
    again, other = overfit(cfg, 5), overfit(cfg, 5, seed=1)
    assert again == losses[:5], (again, losses[:5])
    assert other[0] != losses[0], (other, losses[:5])  # another seed, other weights


def test_the_seed_decides_the_initial_weights():
    """The same seed gives the same weights; another seed changes every tensor drawn at random
    (the rest start at constants: biases, norms, the gate, FiLM, the buffers)."""
    def init(seed):
        torch.manual_seed(seed)
        return make_policy(make_cfg()).state_dict()

    a, b, c = init(0), init(0), init(1)
    assert [k for k in a if not torch.equal(a[k], b[k])] == []
    drawn = {k for k, v in a.items() if v.numel() > 1 and bool((v != v.flatten()[0]).any())}
    assert len(drawn) > 40, sorted(drawn)
    assert {k for k in a if not torch.equal(a[k], c[k])} == drawn, sorted(
        drawn ^ {k for k in a if not torch.equal(a[k], c[k])})


# ---------------------------------------------------------------------------------------------
# Parameter counts (parity across topologies) and the tokenizer
# ---------------------------------------------------------------------------------------------

def test_tiny_parameter_count_by_hand():
    """The tiny preset, counted by hand (D=64, L=4, M=8, H=8, A=4, d=64, P=4, 64 px, 32 px
    patches, stem (16, 32), K=16 keypoints, 12 words, MLPs 128):
      per camera: conv 3->16 3x3 448, conv 16->32 3x3 4,640, FiLM 64->32 2,080, patchify
        8x8 32->64 131,136, pos 4x64 256, keypoint conv 528, kp_embed 1,024, kp_proj 192,
        temperature 1 = 140,305; two cameras 280,610
      words: (103 words + 12 positions) x 64 = 7,360; LIRA queries 8 x 64 = 512
      VLM layer: 2 LayerNorms 256, qkv 12,480, proj 4,160, MLP 8,320 + 8,256 = 33,472; x4 133,888
      decoder: X^(0) 512, phi_p 320, per PFB 2 LayerNorms 256 + Bridge (q 4,160, kv_self,
        kv_query, kv_task 8,320 each, 2 LayerNorms 256, g 1, proj 4,160 = 33,537) + FFN 16,576
        = 50,369, x4 201,476; ln_out 128, head 260 -> 202,696
    total 625,066, for one-to-one and LIRA alike: routing adds no parameters."""
    assert len(lira.VOCAB) == 103
    expect = {"vision": 280_610, "words": 7_360, "LIRA queries": 512, "VLM layers": 133_888,
              "action decoder": 202_696, "total": 625_066}
    for routing in ("one-to-one", "lira", "global", "last-layer"):
        cfg = make_cfg(routing=routing)
        table = lira.parameter_table(cfg)
        assert table == expect, (routing, table)
        assert lira.count_parameters(make_policy(cfg)) == 625_066
    assert sum(v for k, v in expect.items() if k != "total") == expect["total"]


def test_parameter_parity_at_the_paper_size():
    """Parity holds at the paper's sizes too (counted on the meta device)."""
    tables = {r: lira.parameter_table(LiraConfig.paper_sized(routing=r)) for r in lira.ROUTINGS}
    assert len({t["total"] for t in tables.values()}) == 1, tables
    # one PFB per layer: the decoder grows with L, the routing does not change it
    assert tables["lira"]["action decoder"] == tables["one-to-one"]["action decoder"]


def test_parameter_parity_and_strict_load():
    shapes = {}
    for routing, radius in (("one-to-one", 1), ("lira", 1), ("lira", 2), ("global", 1),
                            ("two-layer", 1), ("four-layer", 1)):
        torch.manual_seed(0)
        p = make_policy(make_cfg(routing=routing, radius=radius))
        shapes[(routing, radius)] = {k: tuple(v.shape) for k, v in p.state_dict().items()}
    ref = shapes[("one-to-one", 1)]
    for key, s in shapes.items():
        assert s == ref, key
    base = make_policy(make_cfg(routing="one-to-one"))
    target = make_policy(make_cfg(routing="lira"))
    target.load_state_dict(base.state_dict(), strict=True)
    assert lira.count_parameters(base) == lira.count_parameters(target)


def test_unknown_word_does_not_crash():
    ids = lira.tokenize(["Put the zorblax cube, please!", ""], 6)
    assert ids.shape == (2, 6)
    assert ids[0, 2].item() == 1  # <unk>
    assert ids[1].tolist() == [0] * 6
    cfg = make_cfg()
    batch = fake_batch(cfg, 2)
    batch["instruction"] = ["zorblax quux", ""]
    assert torch.isfinite(make_policy(cfg).predict_chunk(batch)).all()


def test_every_suite_instruction_fits_the_word_budget():
    """The language category measures the policy, not a truncating tokenizer."""
    cfg = LiraConfig.tiny()
    assert cfg.max_words >= sim.MAX_INSTRUCTION_WORDS
    for text in sim.all_instructions():
        words = sim.instruction_words(text)
        assert len(words) <= cfg.max_words, text
        ids = lira.tokenize([text], cfg.max_words)[0]
        assert int((ids != 0).sum()) == len(words), text  # nothing cut


# ---------------------------------------------------------------------------------------------
# Using a trained policy: LiraPolicy.load, select_action and reset
# ---------------------------------------------------------------------------------------------

def save_policy(path, cfg=None, n_action_steps=None):
    """A checkpoint as train.py writes its first keys (torch alone), of a fresh policy."""
    policy = make_policy(cfg or make_cfg())
    extra = {"train_config": {"n_action_steps": n_action_steps}} if n_action_steps else {}
    torch.save({"format": lira.CHECKPOINT_FORMAT, "config": dataclasses.asdict(policy.cfg),
                "state_dict": policy.state_dict(), **extra}, path)
    return policy


def test_a_checkpoint_loads_with_torch_alone(tmp_path):
    """LiraPolicy.load needs lira.py and torch: sim (and so MuJoCo) is never imported."""
    path = tmp_path / "checkpoint.pt"
    save_policy(path, n_action_steps=3)
    code = ("import sys; import lira; p = lira.LiraPolicy.load(sys.argv[1]); "
            "print(sorted(m for m in ('mujoco', 'sim', 'train') if m in sys.modules), p.n_action_steps, p.training)")
    out = subprocess.run([sys.executable, "-c", code, str(path)], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["[]", "3", "False"], out.stdout


def env_observation(cfg, seed=0):
    """An observation dict as PickPlaceEnv gives it, with random pixels."""
    rng = np.random.default_rng(seed)
    S = cfg.image_size
    return {"agentview": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
            "proprio": rng.normal(size=cfg.proprio_dim).astype(np.float32),
            "instruction": "put the red cube on the plate"}


def test_select_action_executes_a_chunk_from_a_queue_then_plans_again(monkeypatch):
    """LeRobot's contract: one observation in, one action out; the chunk's first
    n_action_steps are popped in order, then it plans again; reset() drops the plan."""
    cfg = make_cfg(**SMALL)
    policy = make_policy(cfg).eval()
    policy.n_action_steps = 3
    plans, real = [], policy.predict_chunk
    monkeypatch.setattr(policy, "predict_chunk", lambda b: plans.append(real(b)) or plans[-1])
    obs = [env_observation(cfg, seed) for seed in range(7)]
    policy.reset()
    actions = [policy.select_action(o) for o in obs]
    assert len(plans) == 3 and all(a.shape == (cfg.action_dim,) and a.dtype == np.float32 for a in actions)
    for t, a in enumerate(actions):  # action t: step t % 3 of the plan made at t - t % 3
        np.testing.assert_allclose(a, plans[t // 3][0, t % 3].numpy(), rtol=1e-6)
    policy.reset()
    policy.select_action(obs[0])
    assert len(plans) == 4  # a fresh episode plans at once
    # batched, per environment slot: the same actions as one policy per environment
    policy.reset(2)
    both = [policy.select_actions([obs[t], obs[t + 1]], [0, 1]) for t in range(0, 4, 2)]
    alone = []
    for j in range(2):
        policy.reset()
        alone.append([policy.select_action(obs[t + j]) for t in range(0, 4, 2)])
    np.testing.assert_allclose(np.stack(both), np.stack(alone, 1), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="slots"):
        policy.select_actions([obs[0]], [2])  # only slots 0..n-1 of reset(n)


def readme_block(heading: str) -> str:
    """The first python block under a README heading."""
    text = open(os.path.join(ROOT, "README.md")).read()
    section = text.split(f"## {heading}\n", 1)[1]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


def test_the_readme_runs_a_trained_policy(tmp_path, capsys, monkeypatch):
    """The README's "Use a trained policy" snippet, exactly as written, on a fresh tiny policy
    in runs/tiny/checkpoint.pt (it fails the episode, but runs it to its end)."""
    snippet = readme_block("Use a trained policy")
    assert len([l for l in snippet.splitlines() if l.strip()]) <= 8, snippet
    (tmp_path / "runs" / "tiny").mkdir(parents=True)
    save_policy(tmp_path / "runs" / "tiny" / "checkpoint.pt")
    monkeypatch.chdir(tmp_path)
    exec(compile(snippet, "README.md", "exec"), {})
    assert re.fullmatch(r"success False after 120 steps\n", capsys.readouterr().out)


# =============================================================================================
# sim.py
# =============================================================================================

SIM_FAST = sim.SimConfig(render=False)
SIM_SMALL = sim.SimConfig(image_size=32)


def run_expert(env, seed, options=None, max_steps=None):
    env.reset(seed=seed, options=options)
    for _ in range(max_steps or env.cfg.max_steps):
        obs, reward, terminated, truncated, info = env.step(sim.expert_action(env))
        if terminated or truncated:
            return terminated, info
    return False, info


def project(env, point):
    """Pixel (row, col) of a world point in agentview, from the camera pose and fovy alone."""
    m, d = env.model, env.data
    cam = m.camera("agentview").id
    rot = d.cam_xmat[cam].reshape(3, 3)
    p = rot.T @ (point - d.cam_xpos[cam])  # camera frame: x right, y up, looking along -z
    f = (env.cfg.image_size / 2) / np.tan(np.radians(m.cam_fovy[cam]) / 2)
    half = env.cfg.image_size / 2
    return half - f * p[1] / -p[2], half + f * p[0] / -p[2]


def color_mask(img, channel):
    img = img.astype(int)
    others = [k for k in range(3) if k != channel]
    return img[..., channel] - img[..., others].max(-1) > 60


def place_cube(env, color, xyz):
    adr = env.model.jnt_qposadr[env.model.body(f"cube_{color}").jntadr[0]]
    env.data.qpos[adr:adr + 7] = (*xyz, 1, 0, 0, 0)
    env.data.qvel[:] = 0
    sim.mujoco.mj_forward(env.model, env.data)  # positions and contacts for the new pose


# ---------------------------------------------------------------------------------------------
# The contract: observations, configuration, resets, bad input, an honest success check
# ---------------------------------------------------------------------------------------------

def test_observation_contract():
    env = sim.PickPlaceEnv(SIM_SMALL)
    obs, info = env.reset(seed=3)
    assert set(obs) == {"agentview", "wrist", "instruction", "proprio"}
    for key in ("agentview", "wrist"):
        assert obs[key].shape == (32, 32, 3) and obs[key].dtype == np.uint8, (key, obs[key].shape, obs[key].dtype)
    assert obs["proprio"].shape == (sim.PROPRIO_DIM,) and obs["proprio"].dtype == np.float32
    assert info["target"] in sim.COLORS and info["target"] in obs["instruction"], (info["target"], obs["instruction"])
    assert obs["instruction"] in {t.format(color=c) for t in sim.TRAIN_TEMPLATES for c in sim.COLORS}
    priv = env.privileged_state()
    assert priv.shape == (6,) and priv.dtype == np.float32
    assert np.array_equal(info["privileged"], priv)
    assert np.allclose(priv[:3], env.cube_positions()[info["target"]])
    p = obs["proprio"]
    assert np.allclose(p[:3], env.ee_pos(), atol=1e-6) and 0.1 < p[2] < 0.2, p
    assert p.shape == (4,) and abs(p[3] - 2 * sim.FINGER_OPEN) < 1e-3, p  # starts open
    obs, reward, terminated, truncated, info = env.step(np.array([0.0, 0.0, 0.0, 1.0], np.float32))
    assert isinstance(reward, float) and reward in (0.0, 0.25, 0.5, 0.75, 1.0), reward
    assert (terminated, truncated) == (False, False) and info["is_success"] is False
    assert info["stage"] in sim.STAGES and reward == sim.STAGES.index(info["stage"]) / 4
    assert obs["proprio"][3] < 2 * sim.FINGER_OPEN - 0.005, obs["proprio"]  # closing
    env.close()
    env = sim.PickPlaceEnv(SIM_FAST)
    obs, _ = env.reset(seed=3)
    assert set(obs) == {"instruction", "proprio"}


@pytest.mark.parametrize("kwargs", [
    {"image_size": 8}, {"image_size": 64.0}, {"control_hz": 30}, {"control_hz": 20.0}, {"max_steps": 0},
    {"max_steps": True}, {"timestep": 0}, {"timestep": -0.002}, {"max_delta_m": -0.01}, {"camera_distance": 0},
    {"camera_fovy_deg": 180}, {"wrist_fovy_deg": 0}, {"gap_m": -0.01}, {"home_jitter_m": -0.01},
    {"home": (0.0, 0.16)}, {"camera_lookat": 0.02}])
def test_bad_config_is_rejected(kwargs):
    (name,) = kwargs
    with pytest.raises(ValueError, match=name) as e:
        sim.SimConfig(**kwargs)
    assert "\n" not in str(e.value), str(e.value)


@pytest.mark.parametrize("kwargs, needle", [
    ({"seed": -1}, "seed=-1: expected an integer >= 0"), ({"seed": 1.0}, "seed=1.0"), ({"seed": True}, "seed=True"),
    ({"seed": "3"}, "seed='3'"), ({"options": "camera"}, "options='camera': expected a dict"),
    ({"options": {"perturbation": ("camera",)}}, r"\(category, level\)"),
    ({"options": {"perturbation": "camera"}}, r"\(category, level\)"),
    ({"options": {"perturbation": ("camera", 2.0)}}, "1..5"), ({"options": {"perturbation": ("camera", True)}}, "1..5"),
    ({"options": {"perturbation": (None, 0)}}, "camera")])
def test_bad_reset_arguments_are_one_line_errors(kwargs, needle):
    env = sim.PickPlaceEnv(SIM_FAST)
    with pytest.raises(ValueError, match=needle) as e:
        env.reset(**{"seed": 0, **kwargs})
    assert "\n" not in str(e.value), str(e.value)


def test_none_options_mean_nominal():
    env = sim.PickPlaceEnv(SIM_FAST)
    nominal, _ = env.reset(seed=4)
    obs, info = env.reset(seed=4, options={"perturbation": None, "target": None})
    assert info["perturbation"] is None and obs["instruction"] == nominal["instruction"]
    assert np.array_equal(obs["proprio"], nominal["proprio"])
    obs, info = env.reset(seed=np.int64(4))  # numpy integers are seeds too
    assert info["seed"] == 4 and np.array_equal(obs["proprio"], nominal["proprio"])


def test_observations_and_actions_lie_in_the_stated_spaces():
    env = sim.PickPlaceEnv(SIM_SMALL)
    space = env.observation_space
    assert set(space) == {"agentview", "wrist", "proprio", "instruction"}
    assert space["agentview"].shape == (32, 32, 3) and space["proprio"].shape == (sim.PROPRIO_DIM,)
    for seed in (0, 1):
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            assert space.contains(obs), {k: v for k, v in obs.items() if not space[k].contains(v)}
            action = sim.expert_action(env)
            assert env.action_space.contains(action), action
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        assert space.contains(obs)
    bad = dict(obs, proprio=obs["proprio"].astype(np.float64))
    assert not space.contains(bad) and not space.contains({**obs, "extra": 1})
    assert not env.action_space.contains(np.full(4, 2, np.float32))
    assert set(sim.PickPlaceEnv(SIM_FAST).observation_space) == {"proprio", "instruction"}


def test_reset_without_a_seed_continues_the_envs_own_generator():
    """As in gymnasium: reset(seed=s) seeds it, reset() then draws the next episodes from it."""
    def seeds(first):
        env = sim.PickPlaceEnv(SIM_FAST)
        env.reset(seed=first)
        return [env.reset()[1]["seed"] for _ in range(3)]
    assert seeds(5) == seeds(5) and seeds(5) != seeds(6)
    assert len(set(seeds(5))) == 3
    fresh = sim.PickPlaceEnv(SIM_FAST)
    assert isinstance(fresh.reset()[1]["seed"], int)  # never seeded: from the OS, like gymnasium


def test_sim_flags_use_dashes_like_train_py():
    args = sim.build_parser().parse_args(["--image-size", "32", "--max-steps", "50", "--episodes", "3"])
    assert (args.image_size, args.max_steps, args.episodes) == (32, 50, 3)
    with pytest.raises(SystemExit):
        sim.build_parser().parse_args(["--image_size", "32"])


def test_envs_share_one_renderer_and_draw_their_own_scenes():
    """The envs of a process draw with one renderer (sim._RENDERERS), each from its own model and
    state: an env's images are the same whether another env, perturbed otherwise, draws between
    its steps or not; closing the last env that holds it frees it."""
    act = np.array([0.3, -0.2, -0.5, 1.0], np.float32)
    alone = sim.PickPlaceEnv()
    first = [alone.reset(seed=3, options={"perturbation": ("camera", 5)})[0], alone.step(act)[0]]
    alone.close()
    pair = [sim.PickPlaceEnv(), sim.PickPlaceEnv()]
    assert pair[0]._renderer is pair[1]._renderer
    pair[0].reset(seed=4, options={"perturbation": ("light", 5)})  # the renderer's first env
    again = [pair[1].reset(seed=3, options={"perturbation": ("camera", 5)})[0]]
    pair[0].step(act)  # draws its own scene in between
    again.append(pair[1].step(act)[0])
    for a, b in zip(first, again):
        assert all(np.array_equal(a[k], b[k]) for k in ("agentview", "wrist"))
    assert not np.array_equal(again[1]["agentview"], pair[0].step(act)[0]["agentview"])
    key = pair[0]._renderer_key
    for env in pair:
        env.close()
    assert key not in sim._RENDERERS or not {id(e) for e in pair} & sim._RENDERERS[key]["users"]


def test_nothing_to_step_or_read_before_reset():
    env = sim.PickPlaceEnv(SIM_FAST)
    for call in (lambda: sim.expert_action(env), lambda: env.step(np.zeros(4)), env.privileged_state,
                 env.ee_pos, env.grasped, env.on_plate, env.is_success, env.finger_contacts):
        with pytest.raises(RuntimeError, match=r"call reset\(\) first"):
            call()


def test_a_failed_reset_ends_the_episode(monkeypatch):
    env = sim.PickPlaceEnv(SIM_FAST)
    env.reset(seed=0)
    env.step(sim.expert_action(env))
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=-1)
    with pytest.raises(RuntimeError, match=r"call reset\(\) first"):
        env.step(np.zeros(4))
    env.reset(seed=0)
    env.step(sim.expert_action(env))

    def fail(*args, **kwargs):
        raise RuntimeError("layout failed")

    monkeypatch.setattr(sim, "_layout", fail)  # a failure half-way through, after the options were checked
    with pytest.raises(RuntimeError, match="layout failed"):
        env.reset(seed=1)
    for call in (lambda: env.step(np.zeros(4)), lambda: sim.expert_action(env)):
        with pytest.raises(RuntimeError, match=r"call reset\(\) first"):
            call()


def test_bad_actions_and_options_are_rejected():
    env = sim.PickPlaceEnv(SIM_FAST)
    env.reset(seed=0)
    for bad in (np.zeros(3), np.zeros((4, 1)), np.zeros((2, 2)), [0, 0, np.nan, 0], [np.inf, 0, 0, 0]):
        with pytest.raises(ValueError, match=r"\(4,\)"):
            env.step(bad)
    for options, word in (({"perturbation": ("weather", 1)}, "camera"), ({"perturbation": ("camera", 0)}, "1..5"),
                          ({"perturbation": ("camera", 6)}, "1..5"), ({"target": "purple"}, "green"), ({"colour": "red"}, "target")):
        with pytest.raises(ValueError, match=word):
            env.reset(seed=0, options=options)


def test_step_after_the_end_raises():
    env = sim.PickPlaceEnv(sim.SimConfig(render=False, max_steps=3))
    env.reset(seed=0)
    for _ in range(3):
        *_, truncated, _ = env.step(np.zeros(4))
    assert truncated
    with pytest.raises(RuntimeError):
        env.step(np.zeros(4))


def test_success_check_by_hand():
    env = sim.PickPlaceEnv(SIM_FAST)
    env.reset(seed=0)
    plate = env.plate_top()
    resting = plate + np.array([0.02, 0.0, sim.CUBE_HALF])
    place_cube(env, env.target, resting)
    assert env.is_success(), "cube resting on the plate, released and still"
    place_cube(env, env.target, resting + [0, 0, 0.03])
    assert not env.is_success(), "3 cm above the plate"
    place_cube(env, env.target, resting + [sim.PLATE_RADIUS - 0.01, 0, 0])
    assert not env.is_success(), "beyond plate radius - 1 cm"


def test_hovering_is_not_success():
    env = sim.PickPlaceEnv(SIM_FAST)
    env.reset(seed=0)
    for t in range(env.cfg.max_steps):
        _, _, terminated, truncated, info = env.step(np.zeros(4))
        assert not terminated and not info["is_success"]
    assert truncated and env.t == env.cfg.max_steps


def test_holding_the_cube_over_the_plate_is_not_success():
    env = sim.PickPlaceEnv(SIM_FAST)
    env.reset(seed=0)
    held_low = 0
    for _ in range(env.cfg.max_steps):
        action = sim.expert_action(env)
        if env.grasped():
            action[3] = 1.0  # never let go
        _, _, terminated, truncated, _ = env.step(action)
        assert not terminated, "success while holding the cube"
        held_low += env.on_plate() and bool(env.finger_contacts())
        if truncated:
            break
    assert held_low > 10, f"the test never held the cube at plate height ({held_low} steps)"


# ---------------------------------------------------------------------------------------------
# Actions: scale and direction per axis, clipping, no blow-up
# ---------------------------------------------------------------------------------------------

def test_action_scale_and_direction_per_axis():
    """A full action moves the hand max_delta_m (2 cm) per step along +x, +y, +z of the world
    frame, and -1 moves it back; the other axes stay put."""
    env = sim.PickPlaceEnv(sim.SimConfig(render=False))
    env.reset(seed=5)

    def move(action, n, settle=10):
        for _ in range(n):
            env.step(np.asarray(action, dtype=float))
        for _ in range(settle):
            env.step(np.array([0.0, 0.0, 0.0, -1.0]))
        return env.ee_pos()

    p0 = move([0, 0, 0, -1], 0)
    for axis in range(3):
        for sign in (1, -1):
            action = [0.0, 0.0, 0.0, -1.0]
            action[axis] = sign
            p1 = move(action, 3)
            want = np.zeros(3)
            want[axis] = sign * 3 * env.cfg.max_delta_m
            assert np.abs((p1 - p0) - want).max() < 0.002, (axis, sign, p1 - p0)
            p0 = p1


def test_out_of_range_actions_are_clipped():
    a, b = sim.PickPlaceEnv(SIM_FAST), sim.PickPlaceEnv(SIM_FAST)
    a.reset(seed=0), b.reset(seed=0)
    oa, *_ = a.step([5.0, -3.0, 0.2, 9.0])
    ob, *_ = b.step([1.0, -1.0, 0.2, 1.0])
    assert np.array_equal(oa["proprio"], ob["proprio"])


def test_random_actions_do_not_blow_up():
    env = sim.PickPlaceEnv(SIM_FAST)
    rng = np.random.default_rng(0)
    for seed in range(3):
        env.reset(seed=seed)
        for _ in range(env.cfg.max_steps):
            obs, *_ = env.step(rng.uniform(-1.5, 1.5, size=4))
            assert np.all(np.isfinite(obs["proprio"])) and np.all(np.isfinite(env.data.qpos))
            assert np.abs(obs["proprio"][:3]).max() < 0.35 and np.abs(obs["proprio"][3:6]).max() < 3, obs["proprio"]
            cubes = np.stack(list(env.cube_positions().values()))
            assert np.abs(cubes[:, :2]).max() < 0.5 and -0.05 < cubes[:, 2].min() and cubes[:, 2].max() < 0.4, cubes


# ---------------------------------------------------------------------------------------------
# Cameras: agentview upright and unmirrored, the wrist camera's orientation
# ---------------------------------------------------------------------------------------------

def test_agentview_is_upright_and_not_mirrored():
    # each cube's pixels sit where the camera model projects its centre: a flipped or mirrored
    # image would put the far cubes at the bottom or the +y cubes on the left
    env = sim.PickPlaceEnv(sim.SimConfig())
    checked = 0
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        for channel, color in enumerate(sim.COLORS):
            rows, cols = np.nonzero(color_mask(obs["agentview"], channel))
            if len(rows) < 30:  # partly hidden behind the gripper
                continue
            r, c = project(env, env.cube_positions()[color])
            assert abs(rows.mean() + 0.5 - r) < 3 and abs(cols.mean() + 0.5 - c) < 3, (seed, color, rows.mean(), cols.mean(), r, c)
            assert cols.max() - cols.min() + 1 >= 6, f"{color} cube only {cols.max() - cols.min() + 1} px wide"
            checked += 1
    assert checked >= 9, checked
    # the floor beyond the far table edge shows at the top, never at the bottom
    floor = np.array([0.32, 0.3, 0.28]) * 255
    top, bottom = obs["agentview"][:2].astype(float), obs["agentview"][-2:].astype(float)
    assert np.abs(top - floor).sum(-1).min() < np.abs(bottom - floor).sum(-1).min()


@pytest.mark.parametrize("offset,where", [((0.0, -0.04), "right"), ((0.0, 0.04), "left"),
                                          ((0.04, 0.0), "up"), ((-0.04, 0.0), "down")])
def test_wrist_camera_orientation(offset, where):
    """The wrist image is upright like agentview: image right = +y, image up = the far side of
    the table (-x). With the hand 4 cm off a cube, the cube shows on that side of the picture."""
    env = sim.PickPlaceEnv(sim.SimConfig())
    env.reset(seed=5)
    cube = env.cube_positions()["green"]
    goal = np.array([cube[0] + offset[0], cube[1] + offset[1], 0.16])
    for _ in range(40):
        action = np.append(np.clip((goal - env.ee_pos()) / env.cfg.max_delta_m, -1, 1), -1.0)
        obs, *_ = env.step(action)
    assert np.abs(env.ee_pos() - goal).max() < 0.003, env.ee_pos()
    rows, cols = np.nonzero(color_mask(obs["wrist"], sim.COLORS.index("green")))
    assert len(rows) > 50, len(rows)
    centre = (env.cfg.image_size - 1) / 2
    dy, dx = rows.mean() - centre, cols.mean() - centre  # image down, image right
    got = {"right": dx > 6, "left": dx < -6, "up": dy < -6, "down": dy > 6}
    assert got[where] and abs(dx if where in ("up", "down") else dy) < 2, (where, dy, dx)
    env.close()


def test_wrist_camera_centres_the_cube_above_it():
    env = sim.PickPlaceEnv(sim.SimConfig())
    env.reset(seed=5)
    for _ in range(40):
        cube = env.privileged_state()[:3]
        if np.linalg.norm(env.ee_pos()[:2] - cube[:2]) < 0.004:
            break
        obs, *_ = env.step(sim.expert_action(env))
    rows, cols = np.nonzero(color_mask(obs["wrist"], sim.COLORS.index(env.target)))
    assert len(rows) > 100, len(rows)
    assert abs(rows.mean() - 32) < 6 and abs(cols.mean() - 32) < 6, (rows.mean(), cols.mean())


# ---------------------------------------------------------------------------------------------
# Determinism
# ---------------------------------------------------------------------------------------------

def test_same_seed_same_observations_different_seeds_differ():
    actions = np.random.default_rng(0).uniform(-1, 1, size=(15, 4))

    def rollout(seed, options=None):
        env = sim.PickPlaceEnv(SIM_SMALL)
        obs, _ = env.reset(seed=seed, options=options)
        for a in actions:
            obs, *_ = env.step(a)
        env.close()
        return obs

    for options in (None, {"perturbation": ("noise", 4)}, {"perturbation": ("layout", 5)}):
        a, b, c = rollout(11, options), rollout(11, options), rollout(12, options)
        for key in ("agentview", "wrist", "proprio"):
            assert np.array_equal(a[key], b[key]), (options, key)
        for key in ("agentview", "proprio"):  # like with like: only the seed differs
            assert not np.array_equal(a[key], c[key]), (options, key)


def test_reset_restores_the_nominal_scene_after_a_perturbation():
    env = sim.PickPlaceEnv(SIM_SMALL)
    first, _ = env.reset(seed=4)
    for category in sim.CATEGORIES:
        env.reset(seed=4, options={"perturbation": (category, 5)})
        again, _ = env.reset(seed=4)
        for key in ("agentview", "wrist", "proprio"):
            assert np.array_equal(first[key], again[key]), (category, key)


# ---------------------------------------------------------------------------------------------
# The perturbation suite and language
# ---------------------------------------------------------------------------------------------

def test_each_category_changes_what_it_says():
    env = sim.PickPlaceEnv(SIM_SMALL)
    nominal, _ = env.reset(seed=9)
    changes = {}
    for category in sim.CATEGORIES:
        obs, _ = env.reset(seed=9, options={"perturbation": (category, 5)})
        changes[category] = {k for k in ("agentview", "wrist", "instruction", "proprio")
                             if not np.array_equal(obs[k], nominal[k])}
    assert changes["camera"] == {"agentview"}, changes
    assert changes["noise"] >= {"agentview"} and "wrist" not in changes["noise"], changes
    assert changes["language"] == {"instruction"}, changes
    assert {"agentview", "wrist"} <= changes["light"] and "instruction" not in changes["light"], changes
    assert {"agentview", "wrist"} <= changes["background"], changes
    assert "proprio" in changes["robot"] and "proprio" in changes["noise"], changes
    assert "agentview" in changes["layout"], changes


def test_layout_5_puts_objects_outside_the_training_region():
    env = sim.PickPlaceEnv(SIM_FAST)
    cfg = env.cfg
    for seed in range(5):
        env.reset(seed=seed, options={"perturbation": ("layout", 5)})
        priv = env.privileged_state()
        assert np.abs(priv[:2]).max() > cfg.region_m and np.abs(priv[3:5]).max() > cfg.region_m, priv
        visible = [b for b in ("cube_yellow", "cube_purple", "cube_orange") if env.data.xpos[env.model.body(b).id][2] > 0]
        assert len(visible) == 3, visible


def test_held_out_language_is_never_used_for_training():
    train_texts = {t.format(color=c) for t in sim.TRAIN_TEMPLATES for c in sim.COLORS}
    env = sim.PickPlaceEnv(SIM_FAST)
    for level in range(1, 6):
        for seed in range(6):
            obs, info = env.reset(seed=seed, options={"perturbation": ("language", level), "target": "blue"})
            assert obs["instruction"] not in train_texts, obs["instruction"]
            assert set(sim.PERTURBATIONS["language"][level - 1]["template"]).isdisjoint(sim.TRAIN_TEMPLATES)
            assert info["target"] == "blue"


def fake_scenes(states, instruction="put the red cube on the plate"):
    """A cached_demos-shaped dict of one episode whose frames are the given (cubes {colour:
    xyz}, plate xyz, proprio) states, for pretrain.frame_questions."""
    return {"lengths": np.array([len(states)]), "instructions": np.array([instruction]),
            "cubes": np.stack([np.concatenate([c[k] for k in sim.COLORS]) for c, _, _ in states]),
            "privileged": np.stack([np.concatenate([c["red"], p]) for c, p, _ in states]),
            "proprio": np.stack([q for _, _, q in states]).astype(np.float32)}


def test_grounding_questions_are_answered_in_centimetre_bins_from_the_true_state():
    h = sim.CUBE_HALF
    cubes = {"red": np.array([0.08, -0.08, h]), "green": np.array([-0.08, 0.08, h]),
             "blue": np.array([0.0, 0.013, h])}
    plate = np.array([-0.08, -0.07, 0.012])
    rng = np.random.default_rng(0)
    seen = {}
    for _ in range(300):
        kind = pretrain.QUESTION_TYPES[rng.integers(3)]
        q, xy = pretrain.grounding_question(kind, cubes, plate, "put the red cube on the plate", "red", rng)
        seen[q] = tuple(xy)
    assert seen == {"put the red cube on the plate": (0.08, -0.08), "where does the red cube sit":
                    (0.08, -0.08), "where does the green cube sit": (-0.08, 0.08),
                    "where does the blue cube sit": (0.0, 0.013), "where does the plate sit": (-0.08, -0.07)}
    # 1 cm bins over [-0.16, 0.16] m: the centre of an answer's bin is within 0.5 cm of it
    xy = np.random.default_rng(1).uniform(-0.16, 0.16, (1000, 2))
    bins = pretrain.position_bins(xy)
    assert bins.min() >= 0 and bins.max() == pretrain.BINS - 1 and pretrain.BINS * pretrain.BIN_M > 0.32
    assert np.abs(pretrain.bin_centres(bins) - xy).max() <= pretrain.BIN_M / 2 + 1e-9
    assert pretrain.position_bins([[-1.0, 1.0]]).tolist() == [[0, pretrain.BINS - 1]]  # clipped
    assert pretrain.position_bins([[0.0, 0.0]]).tolist() == [[16, 16]]
    with pytest.raises(ValueError, match="kind="):
        pretrain.grounding_question("count", cubes, plate, "", "red", rng)


def test_pretraining_text_uses_training_words_only():
    """The language suite stays zero-shot: no word it holds out appears in any question, every
    word is in the tokenizer's VOCAB, and every question fits pretrain.vqa_words()."""
    rng = np.random.default_rng(1)
    states = [({c: np.array([*rng.uniform(-0.12, 0.12, 2), rng.uniform(0.02, 0.1)])
                for c in sim.COLORS}, np.array([*rng.uniform(-0.12, 0.12, 2), 0.012]),
               np.array([*rng.uniform(-0.12, 0.12, 2), rng.uniform(0.02, 0.16), 0, 0, 0,
                         rng.uniform(0, 0.076), rng.choice([-1.0, 1.0])])) for _ in range(50)]
    train_words = {w for t in sim.all_instructions(0) for w in sim.instruction_words(t)}
    held = set(sim.held_out_words())
    assert {"transfer", "crimson", "dish", "of", "is"} <= held and not held & train_words
    words, kinds = set(), set()
    for instruction in sim.all_instructions(0):
        demos = fake_scenes(states, instruction)
        for kind, q, xy in pretrain.frame_questions(demos, np.arange(50), rng):
            text = sim.instruction_words(q)
            assert len(text) <= pretrain.vqa_words() and np.shape(xy) == (2,), (q, xy)
            words |= set(text)
            kinds.add(kind)
    assert kinds == set(pretrain.QUESTION_TYPES)
    assert not words & held, words & held
    assert words <= train_words | set(pretrain.QUESTION_WORDS), words - train_words - set(pretrain.QUESTION_WORDS)
    assert all(w in lira.VOCAB_INDEX for w in words)


def test_every_instruction_fits_the_word_budget():
    assert sim.instruction_words("Could you put the RED cube, please?") == ["could", "you", "put", "the", "red", "cube", "please"]
    assert len(sim.all_instructions(0)) == len(sim.TRAIN_TEMPLATES) * len(sim.COLORS)
    for level in range(6):
        longest = max(sim.all_instructions(level), key=lambda t: len(sim.instruction_words(t)))
        assert len(sim.instruction_words(longest)) <= sim.MAX_INSTRUCTION_WORDS, (level, len(sim.instruction_words(longest)), longest)
    assert set(sim.all_instructions()) == set().union(*(sim.all_instructions(level) for level in range(6)))
    # the enumeration holds whatever reset writes
    env = sim.PickPlaceEnv(SIM_FAST)
    for level in range(6):
        for seed in range(6):
            obs, _ = env.reset(seed=seed, options={"perturbation": ("language", level) if level else None})
            assert obs["instruction"] in sim.all_instructions(level), (level, obs["instruction"])
    with pytest.raises(ValueError, match="0..5"):
        sim.all_instructions(6)


SIM_TWO = sim.SimConfig(render=False, task="two-step")


def test_two_step_expert_places_both_cubes_in_the_order_named():
    """The two-step family: the expert puts the first cube named on the plate, then the second;
    env.target follows the step in progress, steps_done counts up 0, 1, 2, reward rises to 1."""
    env = sim.PickPlaceEnv(SIM_TWO)
    assert env.cfg.step_limit == 2 * env.cfg.max_steps and env.cfg.plate_radius > sim.PLATE_RADIUS
    for seed in (10_000_000, 10_000_001, 10_000_002):
        obs, info = env.reset(seed=seed)
        first, second = env.targets
        assert first != second and info["steps_done"] == 0 and env.target == first
        words = sim.instruction_words(obs["instruction"])
        assert words.index(first) < words.index(second), obs["instruction"]
        seen, done = [], False
        while not done:
            obs, reward, terminated, truncated, info = env.step(sim.expert_action(env))
            seen.append((info["steps_done"], env.target))
            done = terminated or truncated
        assert terminated and info["is_success"] and reward == 1.0, (seed, env.t)
        assert [k for k, _ in seen] == sorted(k for k, _ in seen), "steps_done went back"
        assert {k for k, _ in seen} == {0, 1, 2}
        assert all(t == (first if k == 0 else second) for k, t in seen)
        assert all(env.on_plate(c) for c in (first, second))


def test_two_step_rollout_stages_are_of_the_step_in_progress_and_cubes_off_the_table_count():
    """A policy that does step 1 as the expert, then holds still and throws the unnamed cube off
    the table: the episode ends with 1 step done, the second cube's furthest stage "none" (not
    the first cube's "lifted"), and the thrown cube in off_table_at_end and cube_off_table."""
    envs = [sim.PickPlaceEnv(dataclasses.replace(SIM_TWO, max_steps=45))]

    class Policy:
        def reset(self, n):
            pass

        def select_actions(self, observations, slots):
            env = envs[0]
            if env.steps_done() == 0:
                return np.array([sim.expert_action(env)])
            third = next(c for c in sim.COLORS if c not in env.targets)
            adr = env.model.jnt_qposadr[env.model.body(f"cube_{third}").jntadr[0]]
            env.data.qpos[adr:adr + 3] = (0.5, 0.0, -0.3)  # off the table, onto the floor
            return np.array([[0, 0, 0, -1]], np.float32)

    out = sim.rollout(envs, [10_000_000], Policy())
    (e,) = out["episodes"]
    assert (e["success"], e["steps_done"], e["best_stage"]) == (False, 1, "none"), e
    third = next(c for c in sim.COLORS if c not in e["targets"])
    assert e["off_table_at_end"] == [third] and out["failures_by_stage"]["cube_off_table"] == 1
    assert out["failures_by_stage"]["none"] == 1 and e["on_plate_at_end"] == [e["targets"][0]]
    assert sim.off_table((0.0, 0.0, 0.02)) is False and sim.off_table((0.3, 0.0, 0.02)) is True


def test_two_step_questions_ask_for_the_cube_of_the_step_in_progress():
    """pretrain.py --task two-step: an instruction question is answered by the first cube named
    until it rests on the plate, then by the second (step_target)."""
    (ep,) = sim.collect_demos(1, 10_000_000, SIM_TWO)
    first, second = (c for c in sim.instruction_words(ep["instruction"]) if c in sim.COLORS)
    demos = {"lengths": np.array([ep["length"]]), "instructions": np.array([ep["instruction"]]),
             "cubes": ep["cubes"], "privileged": ep["privileged"]}
    targets = [pretrain.step_target(demos, f) for f in range(ep["length"])]
    switch = targets.index(second)
    assert set(targets[:switch]) == {first} and set(targets[switch:]) == {second}
    qs = pretrain.frame_questions(demos, [0, ep["length"] - 1], np.random.default_rng(0),
                                  kinds=["instruction", "instruction"])
    assert np.allclose(qs[0][2], ep["cubes"][0].reshape(3, 3)[sim.COLORS.index(first)][:2])
    assert np.allclose(qs[1][2], ep["cubes"][-1].reshape(3, 3)[sim.COLORS.index(second)][:2])


def test_two_step_success_needs_both_cubes_resting_on_the_plate():
    env = sim.PickPlaceEnv(SIM_TWO)
    env.reset(seed=5)
    first, second = env.targets
    plate = env.plate_top()
    place_cube(env, first, plate + [sim.SPOT_OFFSET, 0, sim.CUBE_HALF])
    assert env.steps_done() == 1 and env.is_success(first) and not env.is_success(second)
    place_cube(env, second, plate + [-sim.SPOT_OFFSET, 0, sim.CUBE_HALF])
    assert env.steps_done() == 2
    place_cube(env, first, plate + [0.15, 0.15, sim.CUBE_HALF])  # the first knocked off
    assert env.steps_done() == 0, "the second alone is not a step done: the order counts"
    # the wider plate is this family's only: one step keeps PLATE_RADIUS
    assert sim.SimConfig().plate_radius == sim.PLATE_RADIUS


def test_two_step_instructions_fit_and_hold_out_their_language():
    train = set(sim.all_instructions(0, "two-step"))
    assert len(train) == len(sim.TWO_STEP_TEMPLATES) * 6  # ordered pairs of the three colours
    for level in range(6):
        for text in sim.all_instructions(level, "two-step"):
            assert len(sim.instruction_words(text)) <= sim.MAX_INSTRUCTION_WORDS, text
            assert level == 0 or text not in train, text
    env = sim.PickPlaceEnv(SIM_TWO)
    for level in range(6):
        for seed in range(4):
            obs, _ = env.reset(seed=seed, options={
                "perturbation": ("language", level) if level else None, "target": "green"})
            assert obs["instruction"] in sim.all_instructions(level, "two-step"), obs["instruction"]
            assert env.targets[0] == "green" and env.targets[1] != "green"
    with pytest.raises(ValueError, match="task"):
        sim.SimConfig(task="three-step")


def test_counterfactual_target_changes_which_cube_counts():
    env = sim.PickPlaceEnv(SIM_FAST)
    obs, info = env.reset(seed=6)
    original, cubes = info["target"], env.cube_positions()
    actions = []
    for _ in range(120):
        actions.append(sim.expert_action(env))
        _, _, terminated, _, _ = env.step(actions[-1])
        if terminated:
            break
    assert terminated
    other = next(c for c in sim.COLORS if c != original)
    obs, info = env.reset(seed=6, options={"target": other})
    assert info["target"] == other and other in obs["instruction"] and original not in obs["instruction"]
    for c, p in env.cube_positions().items():
        assert np.array_equal(p, cubes[c]), "the counterfactual must keep the scene"
    for a in actions:  # the same motions now put the wrong cube on the plate
        _, _, terminated, _, info = env.step(a)
        assert not terminated
    assert env.is_success(original) and not info["is_success"]
    assert run_expert(env, 6, {"target": other})[0]


# ---------------------------------------------------------------------------------------------
# The expert, and closed-loop rollouts of any policy
# ---------------------------------------------------------------------------------------------

def test_expert_succeeds_nominal():
    env = sim.PickPlaceEnv(SIM_FAST)
    results = [run_expert(env, seed)[0] for seed in range(20)]
    assert np.mean(results) >= 0.98, f"expert nominal success {np.mean(results):.2f}, failed seeds {[s for s, r in enumerate(results) if not r]}"


@pytest.mark.parametrize("category", sim.CATEGORIES)
def test_expert_succeeds_at_level_5(category):
    env = sim.PickPlaceEnv(SIM_FAST)
    results = [run_expert(env, 100 + seed, {"perturbation": (category, 5)})[0] for seed in range(10)]
    assert np.mean(results) >= 0.95, f"{category} level 5 success {np.mean(results):.2f}"


def test_expert_retries_after_a_miss():
    env = sim.PickPlaceEnv(SIM_FAST)
    env.reset(seed=2)
    for _ in range(60):  # until the fingers have closed around the cube
        env.step(sim.expert_action(env))
        if env.grip_closed():
            break
    assert env.grasped()
    # snatch the cube away to the free spot farthest from every other object
    others = [p for c, p in env.cube_positions().items() if c != env.target] + [env.plate_top()]
    grid = np.stack(np.meshgrid(np.linspace(-0.12, 0.12, 13), np.linspace(-0.12, 0.12, 13)), -1).reshape(-1, 2)
    spot = grid[np.argmax([min(np.linalg.norm(g - o[:2]) for o in others) for g in grid])]
    adr = env.model.jnt_qposadr[env.model.body(f"cube_{env.target}").jntadr[0]]
    env.data.qpos[adr:adr + 7] = (*spot, sim.CUBE_HALF, 1, 0, 0, 0)
    env.data.qvel[:] = 0
    for _ in range(100):
        _, _, terminated, truncated, _ = env.step(sim.expert_action(env))
        if terminated or truncated:
            break
    assert terminated, f"no success after the miss (t={env.t})"


def test_expert_starts_from_a_closed_gripper():
    env = sim.PickPlaceEnv(SIM_FAST)
    obs, _ = env.reset(seed=8, options={"perturbation": ("robot", 5)})
    assert obs["proprio"][3] < 0.005 and env.grip_closed(), obs["proprio"]  # the gap shows it
    assert run_expert(env, 8, {"perturbation": ("robot", 5)})[0]


def test_staged_reward_rises_to_one():
    env = sim.PickPlaceEnv(SIM_FAST)
    env.reset(seed=1)
    stages = []
    for _ in range(120):
        _, reward, terminated, _, info = env.step(sim.expert_action(env))
        stages.append(info["stage"])
        if terminated:
            break
    assert reward == 1.0 and stages[-1] == "placed"
    assert {"reached", "grasped", "lifted"} <= set(stages), set(stages)


def test_rollout_counts_what_an_oracle_policy_does():
    """sim.rollout with a policy that is the expert on some seeds and holds still on the others:
    those succeed and these fail at stage "none", whatever the lockstep order of the two
    environments; the totals are counted from the episodes."""
    envs = [sim.PickPlaceEnv(sim.SimConfig(image_size=32, max_steps=80)) for _ in range(2)]
    seeds, experts = [40, 41, 42, 43, 44], {40, 43, 44}

    class Policy:  # the expert on some seeds, still on the others; slot j is envs[j]
        def reset(self, n):
            assert n <= len(envs)

        def select_actions(self, observations, slots):
            still = np.array([0, 0, 0, -1], np.float32)
            return np.array([sim.expert_action(envs[j]) if envs[j].seed in experts else still
                             for j in slots])

    out = sim.rollout(envs, seeds, Policy())
    got = {e["seed"]: e["success"] for e in out["episodes"]}
    assert got == {s: s in experts for s in seeds}, got
    assert (out["n_success"], out["n_episodes"], out["success_rate"]) == (3, 5, 3 / 5), out
    failed = [e for e in out["episodes"] if not e["success"]]
    assert all(e["steps"] == 80 and e["best_stage"] == "none" for e in failed), failed
    assert all(e["steps"] < 80 and e["final_stage"] == "placed"
               for e in out["episodes"] if e["success"])
    at_another = sum(e["nearest_cube_at_end"] != e["target"] for e in failed)
    assert out["failures_by_stage"] == {"none": 2, "reached": 0, "grasped": 0, "lifted": 0,
                                        "hand_at_another_cube": at_another,
                                        "other_cube_on_plate": 0, "cube_off_table": 0}, out
    assert all(e["on_plate_at_end"] == [] and e["targets"] == [e["target"]] for e in failed)
    assert all(e["on_plate_at_end"] == [e["target"]] for e in out["episodes"] if e["success"])
    assert out["mean_length"] == pytest.approx(np.mean([e["steps"] for e in out["episodes"]]))
    for env in envs:
        env.close()


# ---------------------------------------------------------------------------------------------
# Demos: collection, the cache on disk, and the process locks it shares with train.py
# ---------------------------------------------------------------------------------------------

def test_collect_demos_is_the_same_for_any_number_of_workers():
    a = sim.collect_demos(4, 20, SIM_SMALL, noise=0.2, workers=1)
    b = sim.collect_demos(4, 20, SIM_SMALL, noise=0.2, workers=2)
    assert [e["seed"] for e in a] == [20, 21, 22, 23]
    for ea, eb in zip(a, b):
        assert ea.keys() == eb.keys()
        for k in ea:
            assert np.array_equal(ea[k], eb[k]), k
    e = a[0]
    T = e["length"]
    assert e["agentview"].shape == (T, 32, 32, 3) and e["wrist"].dtype == np.uint8
    assert e["proprio"].shape == (T, sim.PROPRIO_DIM) and e["actions"].shape == (T, 4) and e["executed"].shape == (T, 4)
    assert e["privileged"].shape == (T, 6) and e["actions"].dtype == np.float32
    assert not np.array_equal(e["actions"], e["executed"]) and np.array_equal(e["actions"][:, 3], e["executed"][:, 3])
    assert all(ep["success"] for ep in a)


def test_replaying_executed_actions_reproduces_success():
    (episode,) = sim.collect_demos(1, 31, SIM_FAST, noise=0.2)
    env = sim.PickPlaceEnv(SIM_FAST)
    obs, _ = env.reset(seed=episode["seed"])
    for t, a in enumerate(episode["executed"]):
        assert np.array_equal(obs["proprio"], episode["proprio"][t]), t
        obs, _, terminated, truncated, _ = env.step(a)
    assert terminated and episode["success"]


def test_bad_demo_and_corruption_arguments_are_rejected():
    for kwargs, needle in (({"n": -1}, "n=-1"), ({"n": 2.0}, "n=2.0"), ({"noise": -0.1}, "noise=-0.1")):
        with pytest.raises(ValueError, match=needle):
            sim.collect_demos(**{"n": 1, "seed": 0, "cfg": SIM_FAST, **kwargs})
    img = np.zeros((32, 32, 3), np.uint8)
    with pytest.raises(ValueError, match="kind='snow'"):  # an unknown kind used to return the image unchanged
        sim.corrupt(img, sim.PERTURBATIONS["noise"][0], "snow", np.random.default_rng(0))


def test_a_demo_worker_that_dies_is_reported_not_waited_for():
    """A worker killed mid-collection (the OOM killer, a group's SIGTERM) ends collect_demos at
    once with ChildProcessError naming its exit code, and no worker is left running; an error
    in a worker is raised in the parent as it is."""
    def kill_the_workers(done, total):
        for p in multiprocessing.active_children():
            os.kill(p.pid, signal.SIGKILL)
    raised = []

    def collect():
        try:
            sim.collect_demos(16, 0, SIM_FAST, workers=2, progress=kill_the_workers)
        except ChildProcessError as e:
            raised.append(str(e))
    waiting = threading.Thread(target=collect, daemon=True)
    waiting.start()
    waiting.join(timeout=60)
    assert not waiting.is_alive(), "collect_demos still waits for a dead worker"
    assert raised and "a demo worker stopped (exit code -9)" in raised[0], raised
    assert not multiprocessing.active_children()
    with pytest.raises(ValueError, match="unknown reset options") as in_one:
        sim.collect_demos(4, 0, SIM_FAST, options={"nonsense": 1})
    with pytest.raises(ValueError) as in_workers:  # a worker's error is raised here, as it is
        sim.collect_demos(4, 0, SIM_FAST, workers=2, options={"nonsense": 1})
    assert str(in_workers.value) == str(in_one.value)


def test_ctrl_c_during_collect_demos_exits_and_leaves_no_workers():
    # Ctrl-C in a terminal sends SIGINT to the whole process group: the parent and its pool workers
    code = ("import sim; sim.collect_demos(40, 0, sim.SimConfig(image_size=32), workers=2, "
            "progress=lambda done, total: print(done, total, flush=True))")
    rc, out, err = interrupt_when([sys.executable, "-c", code], " 40", signal.SIGINT)
    assert rc != 0 and "KeyboardInterrupt" in err, (rc, err[-2000:])
    assert "40 40" not in out, "collect_demos ended before the interrupt"


def test_write_atomic_removes_temp_files_left_by_a_killed_write_only(tmp_path):
    """A dead process's leftover temp file goes; a live run's (writing into the same folder)
    and another file's stay."""
    path = tmp_path / "checkpoint.pt"
    dead, live = dead_pid(), os.getppid()
    (tmp_path / f"checkpoint.pt.{dead}.abc123.tmp").write_bytes(b"half a checkpoint")
    (tmp_path / f"checkpoint.pt.{live}.def456.tmp").write_bytes(b"a live run's save")
    (tmp_path / "other.pt.1.x.tmp").write_bytes(b"not ours")
    sim.write_atomic(str(path), lambda tmp: open(tmp, "wb").write(b"complete"), "the checkpoint")
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "checkpoint.pt", f"checkpoint.pt.{live}.def456.tmp", "other.pt.1.x.tmp"]
    assert path.read_bytes() == b"complete"


def hold_lock(path):
    """A live child process holding the OS lock on `path` (filelock), until it is killed."""
    code = (f"import filelock, time; lock = filelock.FileLock({str(path)!r}); lock.acquire(); "
            f"print('held', flush=True); time.sleep(600)")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def lock_is_free(path) -> bool:
    """Nobody holds the OS lock on `path` (the empty file may stay: it is not a lock by itself)."""
    lock = sim.try_lock(str(path))
    if lock is None:
        return False
    lock.release()
    return True


def unlocked_files(folder) -> list:
    """The names in folder but its lock files, each of which nobody may hold."""
    locks = [p for p in folder.iterdir() if p.name.endswith(".lock")]
    assert all(lock_is_free(p) for p in locks), locks
    return sorted(p.name for p in folder.iterdir() if p not in locks)


def test_try_lock_is_an_os_lock_that_dies_with_its_holder(tmp_path):
    lock = tmp_path / "x.lock"
    held = sim.try_lock(str(lock))
    assert held is not None and sim.try_lock(str(lock)) is None  # held (by us): not taken again
    held.release()
    assert lock_is_free(lock)
    proc = hold_lock(lock)  # another live process
    try:
        assert sim.try_lock(str(lock)) is None
    finally:
        proc.kill(), proc.wait()
    assert lock_is_free(lock)  # SIGKILL: no stale lock to break


def test_demo_collection_lock(tmp_path):
    """Runs side by side collect the same demos once: a live collector is waited for; a lock
    left by a killed one is no lock at all."""
    path = tmp_path / "demos-x.npz"
    lock = tmp_path / "demos-x.npz.lock"
    proc = hold_lock(lock)
    proc.kill(), proc.wait()
    claim = sim.claim_collection(str(path), log=lambda msg: pytest.fail(f"waited: {msg}"))
    assert claim is not None and not lock_is_free(lock)  # ours at once
    claim.release()
    proc, said = hold_lock(lock), []  # another live process is collecting ...
    threading.Timer(0.3, lambda: (path.write_bytes(b"demos"), proc.kill())).start()  # ... and ends
    assert sim.claim_collection(str(path), log=said.append) is None  # it wrote them: not ours to collect
    proc.wait()
    assert len(said) == 1 and "waiting for it" in said[0] and lock_is_free(lock), said


# =============================================================================================
# train.py
# =============================================================================================

def flags(script=train, **kw) -> list:
    """Command-line flags of config fields for script's parser: flags(steps=10) == ["--steps",
    "10"]; a field without a flag of its own: flags(warmup=2) == ["--set", "warmup=2"]."""
    own = script.build_parser()._option_string_actions
    return [x for k, v in kw.items() for x in (("--" + k.replace("_", "-"), str(v)) if "--"
            + k.replace("_", "-") in own else ("--set", f"{k}={v}"))]


SMALL_RUN = dict(demos=3, steps=10, batch_size=4, eval_episodes=2, eval_batch=2, workers=1,
                 ckpt_every=3, warmup=2, log_every=100, eval_steps=20, vlm="scratch", procs=1,
                 lr=2e-3)
SMALL_FLAGS = flags(**SMALL, **SMALL_RUN)
EVAL_FLAGS = flags(eval_episodes=2, eval_batch=2, eval_steps=20, log_every=100)


def small_args(tmp_path, out="run", *extra):
    return SMALL_FLAGS + ["--cache", str(tmp_path / "cache"), "--out", str(tmp_path / out), *extra]


def read_losses(path):
    with open(os.path.join(path, "loss.csv")) as f:
        return [(int(r["step"]), float(r["loss"])) for r in csv.DictReader(f)]


def one_line_error(capsys, *needles):
    """The run's stderr: one line, no traceback, holding every needle."""
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert all(n in err for n in needles), (needles, err)
    return err


def record_initial_weights(monkeypatch):
    """Make train.train save the weights a fresh run starts from to OUT.initial.pt."""
    real = train.train

    def recording(policy, data, cfg, tcfg, device, out, resume=None):
        if resume is None:
            torch.save(policy.state_dict(), out + ".initial.pt")
        return real(policy, data, cfg, tcfg, device, out, resume)
    monkeypatch.setattr(train, "train", recording)


def same_weights(a, b) -> bool:
    a, b = (torch.load(p, weights_only=True) for p in (a, b))
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One SMALL run (10 steps, a checkpoint every 3, 2 evaluation episodes) shared by the
    tests that read a run: tmp/run, its demos in tmp/cache, its first weights tmp/run.initial.pt."""
    tmp = tmp_path_factory.mktemp("train")
    with pytest.MonkeyPatch.context() as mp:
        record_initial_weights(mp)
        assert train.main(small_args(tmp)) == 0
    return tmp


def small_demos(trained):
    """The trained fixture's demos (SMALL, seed 0), from its cache."""
    return train.load_or_collect_demos(train.sim_config(small_cfg()), train.TrainConfig(
        cache=str(trained / "cache"), demos=SMALL_RUN["demos"], log_every=100))


def small_cache_path(cache_dir) -> str:
    """Where the SMALL run's demos (seed 0) are cached in cache_dir."""
    return sim.demo_cache_path(str(cache_dir), train.sim_config(small_cfg()), 0,
                               SMALL_RUN["demos"], train.TrainConfig().demo_noise)


# ---------------------------------------------------------------------------------------------
# TrainConfig validation
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kw,needle", [
    ({"vlm": "x"}, "vlm"),
    ({"threads": (os.cpu_count() or 1) + 1}, "threads"), ({"demo_noise": 1e300}, "demo_noise"),
    ({"demo_noise": float("nan")}, "demo_noise"), ({"seed": train.MAX_SEED + 1}, "seed"),
    ({"steps": 2.0}, "steps"), ({"lr": 0.0}, "lr"),
    ({"eval_seed": 0}, "overlap"), ({"eval_seed": 2**31 - 1}, "eval_seed")])
def test_train_config_validation(kw, needle):
    with pytest.raises(ValueError, match=needle) as e:
        train.TrainConfig(**kw)
    assert "\n" not in str(e.value), str(e.value)


# ---------------------------------------------------------------------------------------------
# Demos and their cache
# ---------------------------------------------------------------------------------------------

def test_damaged_demo_cache_is_rebuilt(tmp_path, capsys, monkeypatch):
    small_run = ["--steps", "2", "--eval-episodes", "1"]
    path = small_cache_path(tmp_path / "cache")
    os.makedirs(tmp_path / "cache")
    with open(path + ".lock", "w") as f:  # a lock file nobody holds (an older format's): no wait
        f.write("1")
    assert train.main(small_args(tmp_path, "a", *small_run)) == 0
    assert "waiting" not in capsys.readouterr().out and lock_is_free(path + ".lock")
    (cache,) = (tmp_path / "cache").glob("demos-*.npz")
    assert str(cache) == path
    good = cache.read_bytes()
    cache.write_bytes(good[: len(good) // 2])  # truncated, as by a full disk or a kill
    assert train.main(small_args(tmp_path, "b", *small_run)) == 0
    out = capsys.readouterr().out
    assert "damaged" in out and str(cache) in out, out[-2000:]
    assert cache.read_bytes() == good  # the same seed gives the same demos, byte for byte


# ---------------------------------------------------------------------------------------------
# The dataset: frames, their chunks, the batches
# ---------------------------------------------------------------------------------------------

def tiny_demos(lengths):
    """Demos by hand: each frame's action holds its global frame number in dx."""
    n = int(sum(lengths))
    actions = np.zeros((n, 4), np.float32)
    actions[:, 0] = np.arange(n)
    return {"lengths": np.array(lengths), "instructions": np.array(["put the red cube on the plate"] * len(lengths)),
            "proprio": np.zeros((n, 8), np.float32), "privileged": np.zeros((n, 6), np.float32),
            "cubes": np.zeros((n, 9), np.float32), "actions": actions,
            "agentview": np.zeros((n, 2, 2, 3), np.uint8), "wrist": np.zeros((n, 2, 2, 3), np.uint8)}


def test_chunks_hold_the_next_H_actions_and_repeat_the_last_past_the_end():
    data = train.ChunkDataset(tiny_demos([3, 5]), LiraConfig.tiny(chunk=4))
    chunks = data.batch(np.arange(8))["actions"][..., 0].int().tolist()  # (frames, H) frame ids
    assert chunks == [[0, 1, 2, 2], [1, 2, 2, 2], [2, 2, 2, 2],  # never into the next episode
                      [3, 4, 5, 6], [4, 5, 6, 7], [5, 6, 7, 7], [6, 7, 7, 7], [7, 7, 7, 7]], chunks


def test_batches_are_uniform_over_frames_and_drawn_by_the_generator():
    lengths = np.array([5, 12, 3, 20])
    data = train.ChunkDataset(tiny_demos(lengths), LiraConfig.tiny())
    idx = data.sample(train.TrainConfig(batch_size=64), torch.Generator().manual_seed(3))
    assert np.array_equal(idx, torch.randint(int(lengths.sum()), (64,),
                                             generator=torch.Generator().manual_seed(3)).numpy())


def test_cached_features_are_the_frozen_vlms_and_give_its_loss():
    """--vlm cached: a batch's T^(l), R^(l) and task mask are what the VLM computes for its
    frames (to float16), with no image in the batch, and Eq. 3 on them is the live forward's."""
    cfg, rng = small_cfg(), np.random.default_rng(0)
    demos = tiny_demos([3, 4])
    for cam in ("agentview", "wrist"):
        demos[cam] = rng.integers(0, 256, (7, cfg.image_size, cfg.image_size, 3), dtype=np.uint8)
    demos["proprio"] = rng.normal(size=(7, cfg.proprio_dim)).astype(np.float32)
    torch.manual_seed(0)
    policy, data = make_policy(cfg), train.ChunkDataset(demos, cfg)
    live = data.batch(np.array([6, 0, 2]))
    assert data.cache_features(policy, torch.device("cpu"), batch=4) > 0  # two chunks of frames
    cached = data.batch(np.array([6, 0, 2]))
    assert "agentview" not in cached and cached["query_feats"].dtype == torch.float32
    task, query, valid, _ = policy.features(live)
    torch.testing.assert_close(cached["query_feats"], query, atol=2e-3, rtol=2e-3)
    torch.testing.assert_close(cached["task_hidden"][:, 1:], torch.stack(task, 1), atol=2e-3,
                               rtol=2e-3)  # T^(l), l = 0..L-1: the hidden states leaving each layer
    assert torch.equal(cached["task_valid"], valid)
    assert policy(cached)[0].item() == pytest.approx(policy(live)[0].item(), rel=1e-3)


@pytest.mark.parametrize("layers", [4, 8])
@pytest.mark.parametrize("routing", ["lira", "one-to-one"])
def test_query_path_over_the_cache_is_the_full_forward(layers, routing):
    """--lira-queries tuned/fresh: R^(l) from TinyVLM.query_features over the task tokens'
    cached hidden states, and the actions decoded from them, equal the full forward's; the
    gradient of Eq. 3 reaches the query tokens and the decoder and nothing in the VLM."""
    cfg = LiraConfig.tiny(layers=layers, routing=routing)
    torch.manual_seed(layers)
    policy = make_policy(cfg)
    policy.vlm.query.tokens.data.normal_()  # queries unlike the init, to be seen in R
    tcfg = train.TrainConfig.tiny(lira_queries="tuned")
    train.adapt_vlm(policy, tcfg)
    batch = fake_batch(cfg, 5, seed=layers)
    batch["instruction"][1], batch["instruction"][3] = "", "put it"  # padded words
    batch["words"] = lira.tokenize(batch["instruction"], cfg.max_words)
    hidden, valid, _ = policy.vlm([batch["agentview"], batch["wrist"]], batch["words"])
    N = cfg.n_task
    task_hidden = torch.stack([h[:, :N] for h in hidden], 1).detach()  # (B, L+1, N, D)
    full_R = torch.stack([h[:, N:] for h in hidden[1:]], 1)  # (B, L, M, D)
    R = policy.vlm.query_features(task_hidden[:, :-1], valid)
    torch.testing.assert_close(R, full_R, atol=1e-5, rtol=1e-5)
    cached = {"task_hidden": task_hidden, "task_valid": valid, "proprio": batch["proprio"],
              "actions": batch["actions"]}
    torch.testing.assert_close(policy.chunk(cached), policy.chunk(batch), atol=1e-5,
                               rtol=1e-5)
    policy.zero_grad()
    policy(cached)[0].backward()
    assert policy.vlm.query.tokens.grad is not None and policy.vlm.query.tokens.grad.abs().sum() > 0
    assert all(p.grad is not None for p in policy.decoder.parameters())
    assert all(p.grad is None for n, p in policy.vlm.named_parameters() if n != "query.tokens")
    opt = train.make_optimizer(policy, tcfg, torch.device("cpu"))
    trained = {id(p) for g in opt.param_groups for p in g["params"]}
    assert id(policy.vlm.query.tokens) in trained and not any(
        id(p) in trained for n, p in policy.vlm.named_parameters() if n != "query.tokens")


def test_query_path_masks_padded_words_as_the_full_forward_does():
    """Padded words are keys to no query: whatever the cache holds at their positions, R^(l) is
    the same, and a sample without padding attends to every task token."""
    cfg = small_cfg()
    torch.manual_seed(0)
    vlm = make_policy(cfg).vlm
    B, L, N, D = 3, cfg.layers, cfg.n_task, cfg.width
    task_inputs = torch.randn(B, L, N, D)
    valid = torch.ones(B, N, dtype=torch.bool)
    valid[0, 2:cfg.max_words] = False  # words first: sample 0 has two words
    R = vlm.query_features(task_inputs, valid)
    changed = task_inputs.clone()
    changed[0, :, 2:cfg.max_words] = 100.0  # only sample 0's padded positions
    again = vlm.query_features(changed, valid)
    torch.testing.assert_close(again, R)
    changed[1, :, 5] = 100.0  # a valid position of sample 1: seen by its queries
    assert not torch.allclose(vlm.query_features(changed, valid)[1], R[1])


def test_trained_queries_same_seed_same_losses_and_resume_continues_them(tmp_path):
    """--lira-queries tuned over the cache: the same seed gives the same losses; 3 steps, a
    checkpoint, then 3 more from it equal 6 steps straight (the queries' optimizer state too)."""
    cfg, rng = LiraConfig.tiny(), np.random.default_rng(0)
    demos = tiny_demos([5, 6])
    for cam in ("agentview", "wrist"):
        demos[cam] = rng.integers(0, 256, (11, cfg.image_size, cfg.image_size, 3), dtype=np.uint8)
    demos["proprio"] = rng.normal(size=(11, cfg.proprio_dim)).astype(np.float32)
    tcfg = train.TrainConfig.tiny(lira_queries="tuned", steps=6, batch_size=4, warmup=2,
                                  ckpt_every=3, log_every=1e9, procs=1)

    def run(out, steps, resume=None):
        policy = train.make_policy(cfg, tcfg, demos) if resume is None else train.adapt_vlm(
            lira.load_checkpoint(str(out / "checkpoint.pt"))[0], tcfg)
        data = train.ChunkDataset(demos, cfg)
        data.cache_features(policy, torch.device("cpu"), queries=False)
        payload = None if resume is None else torch.load(out / "checkpoint.pt", weights_only=True)
        history = train.train(policy, data, cfg, replace_steps(tcfg, steps), torch.device("cpu"),
                              str(out), payload)
        return [h[1] for h in history], policy.vlm.query.tokens.detach().clone()

    def replace_steps(t, n):
        return dataclasses.replace(t, steps=n)
    for d in ("a", "b", "c"):
        (tmp_path / d).mkdir()
    straight, q_straight = run(tmp_path / "a", 6)
    again, _ = run(tmp_path / "b", 6)
    assert straight == again
    run(tmp_path / "c", 3)
    resumed, q_resumed = run(tmp_path / "c", 6, resume=True)
    assert resumed == pytest.approx(straight, rel=1e-6) and torch.allclose(q_resumed, q_straight)


def test_fresh_queries_take_any_M_and_the_lira_queries_modes_train_what_they_say(
        tmp_path, monkeypatch):
    """--lira-queries frozen trains the decoder alone; tuned the pretrained tokens too; fresh
    new ones of any M over the same frozen layers (the pretrained VLM refuses another M else)."""
    demos = {"actions": np.zeros((4, 4), np.float32), "proprio": np.zeros((4, 4), np.float32)}
    vlm = lira.read_checkpoint("docs/tinyvlm-L4.pt", fmt=train.VLM_FORMAT)["state_dict"]
    for mode, M in (("frozen", 8), ("tuned", 8), ("fresh", 24)):
        tcfg = train.TrainConfig.tiny(lira_queries=mode)
        policy = train.make_policy(LiraConfig.tiny(queries=M), tcfg, demos)
        tokens = policy.vlm.query.tokens
        assert tokens.requires_grad == (mode != "frozen")
        assert [n for n, p in policy.vlm.named_parameters() if p.requires_grad] == (
            [] if mode == "frozen" else ["query.tokens"])
        assert torch.equal(tokens.detach(), vlm["query.tokens"].float()) == (mode != "fresh")
        assert torch.equal(policy.vlm.layers[0].attn.qkv.weight.detach(),
                           vlm["layers.0.attn.qkv.weight"].float())
    with pytest.raises(ValueError, match="--lira-queries fresh takes any M"):
        train.vlm_payload(train.TrainConfig.tiny(), LiraConfig.tiny(queries=24))


# ---------------------------------------------------------------------------------------------
# The training step and the loop: the smoke run, learning, the seed
# ---------------------------------------------------------------------------------------------

def test_smoke_run_writes_every_artifact(trained):
    out = trained / "run"
    for name in ("checkpoint.pt", "metrics.json", "loss.csv", "rollout.gif"):
        assert (out / name).stat().st_size > 0, name
    assert lock_is_free(out / ".lock"), "the run left its folder locked"
    m = json.loads((out / "metrics.json").read_text())
    episodes = m["episodes"]
    assert m["n_episodes"] == len(episodes) == 2, (m["n_episodes"], len(episodes))
    assert m["n_success"] == sum(e["success"] for e in episodes), m["n_success"]
    assert m["success_rate"] == m["n_success"] / m["n_episodes"], m["success_rate"]
    assert m["ci95"] == pytest.approx(sim.wilson(m["n_success"], m["n_episodes"])), m["ci95"]
    assert m["mean_length"] == pytest.approx(np.mean([e["steps"] for e in episodes]))
    assert [e["seed"] for e in episodes] == [10_000_000, 10_000_001]  # disjoint from training seeds
    assert {"demos_s", "train_s", "eval_s"} <= set(m["phases"])
    assert {"torch", "mujoco", "numpy", "python"} <= set(m["versions"])
    losses = read_losses(out)
    assert [s for s, _ in losses] == list(range(1, 11)) and all(np.isfinite([l for _, l in losses]))
    payload = torch.load(out / "checkpoint.pt", weights_only=True)
    assert payload["step"] == 10
    history = [(int(h[0]), h[1]) for h in payload["history"].tolist()]
    assert history == losses, (history, losses)  # the curve on disk is the checkpoint's


def test_the_loop_learns_and_its_seed_decides_the_batches(trained, tmp_path):
    """train() on the smoke run's demos: 100 steps bring the action L1 over every frame down
    by a tenth or more (10 steps, the smoke run's, are too few: its loss is noise); with the
    same weights, seed 1's sampler draws other batches than seed 0's."""
    cfg, demos = small_cfg(), small_demos(trained)
    data = train.ChunkDataset(demos, cfg)
    every_frame = data.batch(np.arange(data.n))

    def run(seed, steps):
        torch.manual_seed(0)
        policy = make_policy(cfg)
        policy.set_normalization(demos["actions"], demos["proprio"])
        with torch.no_grad():
            before = policy(every_frame)[1]["loss"]
        tcfg = train.TrainConfig(seed=seed, steps=steps, batch_size=8, warmup=2, ckpt_every=steps,
                                 log_every=1e9, procs=1)
        history = train.train(policy, data, cfg, tcfg, torch.device("cpu"), str(tmp_path / f"{seed}-{steps}"))
        with torch.no_grad():
            after = policy(every_frame)[1]["loss"]
        return before, after, [h[1] for h in history]

    before, after, curve = run(0, 100)
    assert after < 0.9 * before, (before, after)
    assert np.mean(curve[-5:]) < np.mean(curve[:5]), (curve[:5], curve[-5:])
    a, b = run(0, 3)[2], run(1, 3)[2]
    assert a != b, (a, b)


def test_first_losses_and_demos_are_pinned(trained):
    """The SMALL run's first five losses (seed 0, one torch thread), pinned: a change in the
    demos, the sampler, the model's initialisation (the vocabulary's size included), the
    optimiser or the schedule moves these numbers."""
    before = [2.955564498901367, 2.940140724182129, 3.067774772644043, 2.7387735843658447,
              3.131377935409546]
    got = [loss for _, loss in read_losses(trained / "run")[:5]]
    assert got == pytest.approx(before, rel=1e-5), (got, before)
    m = json.loads((trained / "run" / "metrics.json").read_text())
    with np.load(m["demo_cache"]) as d:
        assert d["lengths"].tolist() == [35, 37, 30] and d["seeds"].tolist() == [0, 1, 2]


def test_another_seed_gives_other_demos_initial_weights_and_loss_curve(trained, monkeypatch):
    record_initial_weights(monkeypatch)
    assert train.main(small_args(trained, "seed1", "--seed", "1", "--steps", "3",
                                 "--eval-episodes", "1")) == 0
    a, b = (json.loads((trained / r / "metrics.json").read_text()) for r in ("run", "seed1"))
    assert a["demo_cache"] != b["demo_cache"]
    with np.load(a["demo_cache"]) as da, np.load(b["demo_cache"]) as db:
        assert db["seeds"].tolist() == [100_000, 100_001, 100_002]
        assert da["actions"].shape != db["actions"].shape or not np.array_equal(da["actions"], db["actions"])
    assert not same_weights(trained / "run.initial.pt", trained / "seed1.initial.pt")
    got = [loss for _, loss in read_losses(trained / "seed1")]
    assert got == pytest.approx([3.186194658279419, 4.024772644042969, 3.1612389087677], rel=1e-5), got
    assert got != [loss for _, loss in read_losses(trained / "run")[:3]]


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(trained, capsys, monkeypatch):
    real = LiraPolicy.forward
    calls = {"n": 0}

    def nan_at_step_5(self, batch):
        calls["n"] += 1
        loss, info = real(self, batch)
        if calls["n"] >= 5:
            loss = loss * float("nan")
            info = {**info, "loss": float("nan")}
        return loss, info
    monkeypatch.setattr(LiraPolicy, "forward", nan_at_step_5)
    assert train.main(small_args(trained, "nan")) == 1
    one_line_error(capsys, "step 5", "step 3")
    payload = torch.load(trained / "nan" / "checkpoint.pt", weights_only=True)
    assert payload["step"] == 3
    assert all(torch.isfinite(v).all() for v in payload["state_dict"].values() if v.is_floating_point())


# ---------------------------------------------------------------------------------------------
# Checkpoints and resume
# ---------------------------------------------------------------------------------------------

CHECKPOINT_KEYS = {"format", "config", "state_dict", "train_config", "optimizer", "step",
                   "sampler_state", "torch_rng", "history", "train_s", "trained_weights"}


def test_checkpoint_round_trip(tmp_path):
    cfg = make_cfg()
    torch.manual_seed(0)
    policy = make_policy(cfg).eval()
    policy.set_normalization(torch.randn(100, cfg.action_dim) * 3, torch.randn(100, cfg.proprio_dim))
    tcfg = train.TrainConfig(out=str(tmp_path))
    opt = train.make_optimizer(policy, tcfg, torch.device("cpu"))
    train.save_checkpoint(policy, tcfg, opt, torch.Generator(), 7, [(7, 1.0, 1e-3)],
                          str(tmp_path), 0.0, train.EMA(policy, tcfg.ema))
    loaded, payload = lira.load_checkpoint(str(tmp_path / "checkpoint.pt"), cfg)
    assert set(payload) == CHECKPOINT_KEYS and payload["step"] == 7, sorted(payload)
    batch = fake_batch(cfg, 3)
    assert torch.equal(policy.predict_chunk(batch), loaded.eval().predict_chunk(batch))
    for k, v in policy.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]  # no temp file left


def test_load_rejects_foreign_files(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    for path in (junk, other):
        with pytest.raises(ValueError, match="not a lira checkpoint"):
            lira.load_checkpoint(str(path))
    with pytest.raises(FileNotFoundError):
        lira.load_checkpoint(str(tmp_path / "missing.pt"))
    good = tmp_path / "good.pt"
    plumbing.save_atomic({"format": lira.CHECKPOINT_FORMAT, "config": dataclasses.asdict(make_cfg()),
                       "state_dict": LiraPolicy(make_cfg()).state_dict()}, str(good))
    with pytest.raises(ValueError, match="width: checkpoint 64, expected 32"):
        lira.load_checkpoint(str(good), make_cfg(width=32))


def tamper(payload, how):
    if how == "unknown config key":
        payload["config"]["colour"] = "red"
    elif how == "invalid config":
        payload["config"]["routing"] = "diagonal"
    elif how == "config missing":
        del payload["config"]
    elif how == "state_dict missing":
        del payload["state_dict"]
    elif how == "weights that do not fit":
        payload["state_dict"].pop("decoder.action_queries")
    elif how == "NaN in a weight":
        payload["state_dict"]["decoder.head.weight"][0, 0] = float("nan")
    return payload


@pytest.mark.parametrize("how,needle", [
    ("unknown config key", "unknown keys ['colour']"), ("invalid config", "routing"),
    ("config missing", "damaged"), ("state_dict missing", "damaged"),
    ("weights that do not fit", "do not fit"), ("NaN in a weight", "non-finite")])
def test_tampered_checkpoint_is_a_one_line_error(trained, tmp_path, capsys, how, needle):
    """A checkpoint that still unpickles but is not what lira.py writes: one line naming the
    file, from load_checkpoint and from --eval-only (exit 2), with nothing written."""
    payload = torch.load(trained / "run" / "checkpoint.pt", weights_only=True)
    path = str(tmp_path / "tampered.pt")
    torch.save(tamper(payload, how), path)
    with pytest.raises(ValueError, match=re.escape(needle)) as e:
        lira.load_checkpoint(path)
    assert path in str(e.value) and "\n" not in str(e.value), str(e.value)
    assert train.main(["--eval-only", path, "--out", str(tmp_path / "ev")]) == 2
    one_line_error(capsys, path, needle)
    assert not (tmp_path / "ev").exists()


def test_same_seed_same_loss_curve_and_resume_after_interrupt(trained, monkeypatch):
    ref = read_losses(trained / "run")
    original = train.save_checkpoint

    def save_then_interrupt(*args, **kw):  # Ctrl-C right after the step-6 checkpoint
        original(*args, **kw)
        if inspect.signature(original).bind(*args, **kw).arguments["step"] == 6:
            raise KeyboardInterrupt

    record_initial_weights(monkeypatch)
    monkeypatch.setattr(train, "save_checkpoint", save_then_interrupt)
    args = small_args(trained, "interrupted")
    assert train.main(args) == 130
    monkeypatch.setattr(train, "save_checkpoint", original)
    assert same_weights(trained / "run.initial.pt", trained / "interrupted.initial.pt")
    payload = torch.load(trained / "interrupted" / "checkpoint.pt", weights_only=True)
    assert payload["step"] == 6
    assert train.main(args + ["--resume"]) == 0
    got = read_losses(trained / "interrupted")
    assert got == ref, (got, ref)
    a, b = (torch.load(trained / r / "checkpoint.pt", weights_only=True) for r in ("run", "interrupted"))
    for key in ("state_dict", "trained_weights"):  # the average and the trained weights resume too
        assert all(torch.equal(x, y) for x, y in zip(*(
            p[key].values() if key == "state_dict" else p[key] for p in (a, b)))), key


def test_the_weights_average_is_what_is_saved_and_evaluated(tmp_path):
    """EMA: the average follows decay min(ema, (1+t)/(10+t)); the checkpoint's state_dict (what
    --eval-only and LiraPolicy.load read) is the average, "trained_weights" the weights training
    goes on from; with ema 0, the last weights and no "trained_weights"."""
    cfg = make_cfg()
    torch.manual_seed(0)
    policy = make_policy(cfg)
    tcfg = train.TrainConfig(out=str(tmp_path), ema=0.5)
    ema = train.EMA(policy, tcfg.ema)
    expect = [p.detach().clone() for p in ema.params]
    for t in range(3):
        with torch.no_grad():
            for p in ema.params:
                p.add_(1.0)
        beta = min(0.5, (1 + t) / (10 + t))
        expect = [beta * e + (1 - beta) * p.detach() for e, p in zip(expect, ema.params)]
        ema.update(t)
    assert all(torch.allclose(a, e) for a, e in zip(ema.average, expect))
    opt, before = train.make_optimizer(policy, tcfg, torch.device("cpu")), [p.detach().clone() for p in ema.params]
    train.save_checkpoint(policy, tcfg, opt, torch.Generator(), 3, [(3, 1.0, 1e-3)], str(tmp_path), 0, ema)
    payload = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert all(torch.equal(a, p) for a, p in zip(payload["trained_weights"], ema.params))
    saved = lira.load_checkpoint(str(tmp_path / "checkpoint.pt"))[0]
    trained_names = [n for n, p in policy.named_parameters() if p.requires_grad]
    assert all(torch.equal(dict(saved.named_parameters())[n], a)
               for n, a in zip(trained_names, ema.average))
    assert all(torch.equal(p, b) for p, b in zip(ema.params, before))  # swapped back
    train.save_checkpoint(policy, train.TrainConfig(ema=0.0), opt, torch.Generator(), 3,
                          [(3, 1.0, 1e-3)], str(tmp_path), 0, train.EMA(policy, 0.0))
    payload = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert "trained_weights" not in payload
    assert torch.equal(payload["state_dict"][trained_names[0]], ema.params[0])


def test_two_processes_train_as_one_and_repeat(trained):
    """--procs 2: each process takes half of the same global batch and the gradients are
    averaged, so the loss curve is the one-process curve up to float rounding, and the same seed
    gives the same curve again; its checkpoint resumes in one process."""
    ref = read_losses(trained / "run")
    runs = []
    for name in ("ddp-a", "ddp-b"):
        assert train.main(small_args(trained, name, "--procs", "2")) == 0
        runs.append(read_losses(trained / name))
    assert runs[0] == runs[1], runs
    assert [s for s, _ in runs[0]] == [s for s, _ in ref]
    assert [l for _, l in runs[0]] == pytest.approx([l for _, l in ref], rel=1e-4, abs=1e-5)
    a, b = (torch.load(trained / r / "checkpoint.pt", weights_only=True)["state_dict"]
            for r in ("run", "ddp-a"))
    assert all(torch.allclose(a[k], b[k], atol=1e-4) for k in a if a[k].is_floating_point())
    m = json.loads((trained / "ddp-a" / "metrics.json").read_text())  # evaluated in two halves
    assert [e["seed"] for e in m["episodes"]] == [10_000_000, 10_000_001] and m["processes"] == 2
    assert train.main(small_args(trained, "ddp-a", "--procs", "1", "--steps", "12", "--resume")) == 0
    assert [s for s, _ in read_losses(trained / "ddp-a")] == list(range(1, 13))


def _rows(rank: int, step: int, n: int = 1001) -> torch.Tensor:  # a rank's gradients at a step
    return torch.randn(n, generator=torch.Generator().manual_seed(100 * step + rank)) * 1e3 ** rank


def _slots_helper(steps: int):  # rank 1: the same sums as rank 0, each checked against gloo's
    for step in range(steps):
        mine = _rows(1, step)
        summed, reduced = plumbing._sum_in_slots(mine.clone()), mine.clone()
        torch.distributed.all_reduce(reduced)
        if not torch.equal(summed, reduced):
            raise AssertionError(step)  # the process exits 1: rank 0's ranks() raises
    assert plumbing.my_share() is None


def test_gradients_summed_in_shared_memory_equal_gloos_all_reduce():
    """The two ranks' sum through the alternating shared slots is, step after step, bit for bit
    what gloo's all-reduce gives, on both ranks; the slots' folder is gone afterwards."""
    with plumbing.ranks(2, _slots_helper, (5,), threads=1):
        folder = plumbing._SLOTS["folder"]
        for step in range(5):
            summed = plumbing._sum_in_slots(_rows(0, step).clone())
            reduced = _rows(0, step).clone()
            torch.distributed.all_reduce(reduced)
            assert torch.equal(summed, reduced) and torch.equal(summed, _rows(0, step) + _rows(1, step))
    assert not os.path.exists(folder) and not plumbing._SLOTS


def _dies_after_one_sum():  # rank 1: one sum with rank 0, then it dies
    plumbing._sum_in_slots(torch.ones(10))
    os._exit(3)


def test_a_rank_that_dies_mid_training_is_named_not_waited_for():
    """The barrier of the gradients' sum is a pipe per helper: a helper that dies closes its
    end, so rank 0's next sum fails at once and ranks() says which process stopped."""
    t0 = time.monotonic()
    with pytest.raises(plumbing.TrainingFailed, match=r"process 1 of 2 stopped \(exit code 3\)"):
        with plumbing.ranks(2, _dies_after_one_sum, (), threads=1):
            assert torch.equal(plumbing._sum_in_slots(torch.ones(10)), torch.full((10,), 2.0))
            plumbing._sum_in_slots(torch.ones(10))
    assert time.monotonic() - t0 < 60 and not plumbing._SLOTS


def test_procs_must_divide_the_batch(tmp_path, capsys):
    assert train.main(small_args(tmp_path, "p3", "--procs", "3")) == 2
    one_line_error(capsys, "--procs 3: expected a divisor of --batch-size 4")
    assert not (tmp_path / "p3").exists()


def test_resume_from_other_config_exit_2(trained, capsys):
    ckpt = str(trained / "run" / "checkpoint.pt")
    args = small_args(trained, "other") + ["--set", "width=64", "--resume", ckpt]
    assert train.main(args) == 2
    one_line_error(capsys, "width")


@pytest.mark.parametrize("case", ["steps equal", "steps below", "other demos", "no training state"])
def test_resume_refused_before_any_work(trained, tmp_path, capsys, case):
    ckpt = str(trained / "run" / "checkpoint.pt")  # 10 steps done
    extra, needle = {"steps equal": (["--steps", "10"], "--steps 10"),
                     "steps below": (["--steps", "5"], "--steps 5"),
                     "other demos": (["--steps", "20", "--demos", "4"], "--demos 3"),
                     "no training state": (["--steps", "20"], "no training state")}[case]
    if case == "no training state":
        payload = torch.load(ckpt, weights_only=True)
        ckpt = str(tmp_path / "weights-only.pt")
        torch.save({k: payload[k] for k in ("format", "config", "state_dict")}, ckpt)
    assert train.main(small_args(tmp_path, "resumed", "--resume", ckpt, *extra)) == 2
    one_line_error(capsys, needle, ckpt)
    assert not (tmp_path / "cache").exists(), "demos were collected before the refusal"


# ---------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------

def test_wilson_interval_by_hand():
    # p = 1/2, n = 10: centre 1/2, half-width 1.96 sqrt(0.025 + 0.0096) / 1.38416 = 0.2634
    assert sim.wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    # k = 0, n = 2: centre = half-width = (1.96^2 / 4) / (1 + 1.96^2 / 2) = 0.3288
    assert sim.wilson(0, 2) == pytest.approx((0.0, 0.6576), abs=1e-4)
    assert sim.wilson(2, 2) == pytest.approx((0.3424, 1.0), abs=1e-4)


def test_eval_only_writes_beside_the_run_never_over_it(trained, capsys):
    run = trained / "run"
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    assert train.main(["--eval-only", str(run / "checkpoint.pt"), *EVAL_FLAGS]) == 0  # OUT: its folder
    folder = run / "eval-seed10000000-n2-eval-steps20"  # named by the settings that decide it
    assert str(folder) == train.eval_folder(train.TrainConfig(out=str(run), eval_episodes=2,
                                                              eval_steps=20))
    assert train.eval_folder(train.TrainConfig(out="o")) != train.eval_folder(
        train.TrainConfig(out="o", n_action_steps=2))
    assert train.eval_folder(train.TrainConfig(out="o")) != train.eval_folder(
        train.TrainConfig(out="o"), "-suite-L1-n1")
    assert f"[eval] results in {folder}" in capsys.readouterr().out
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before
    assert unlocked_files(folder) == ["metrics.json", "rollout.gif"]
    a, b = (json.loads((d / "metrics.json").read_text()) for d in (run, folder))
    assert a["episodes"] == b["episodes"] and a["success_rate"] == b["success_rate"]
    assert b["checkpoint"] == str(run / "checkpoint.pt") and b["train_steps"] == 10


def test_suite_evaluates_a_checkpoint_beside_it_with_the_probe(trained, capsys):
    """study.py --suite: the nominal episodes as --eval-only gives them, the attention probe of
    every PFB, and every category at each level plus the grounding control, on the first
    --suite-episodes seeds, in a folder beside the checkpoint named by the suite."""
    run = trained / "run"
    assert study.main(["--suite", str(run / "checkpoint.pt"), "--levels", "1", "2",
                       "--suite-episodes", "1", *flags(study, eval_episodes=2, eval_batch=2,
                                                       eval_steps=20, log_every=100)]) == 0
    folder = run / "eval-seed10000000-n2-eval-steps20-suite-L12-n1"
    m = json.loads((folder / "metrics.json").read_text())
    nominal = json.loads((run / "metrics.json").read_text())
    assert m["episodes"] == nominal["episodes"]
    assert set(m["perturbation"]) == {*sim.CATEGORIES, "grounding"}
    assert all(list(m["perturbation"][c]) == ["1", "2"] for c in sim.CATEGORIES)
    assert all(r["n_episodes"] == 1 for row in m["perturbation"].values() for r in row.values())
    assert len(m["attention"]["pfb"]) == nominal["config"]["layers"]
    assert "[attention]" in capsys.readouterr().out


@pytest.mark.parametrize("extra,needle", [
    (["--suite", "/nonexistent/ckpt.pt"], "no such checkpoint"),
    (["--suite", __file__, "--steps", "5"], "--steps"), (["--suite", __file__, "--levels", "6"], "levels"),
    (["--suite", __file__, "--suite-episodes", "-1"], "--suite-episodes -1: expected an integer >= 0")])
def test_bad_suite_flags_refused_in_one_line(tmp_path, capsys, extra, needle):
    assert study.main(extra + ["--out", str(tmp_path / "o")]) == 2
    one_line_error(capsys, needle)
    assert not (tmp_path / "o").exists()


def test_two_step_task_trains_and_reports_each_step(tmp_path, capsys):
    """--task two-step: two-step demos (two cubes named), each step's success in the metrics and
    the summary line; --eval-only evaluates the task the checkpoint was trained on."""
    assert train.main(small_args(tmp_path, "two", "--task", "two-step")) == 0
    m = json.loads((tmp_path / "two" / "metrics.json").read_text())
    assert m["train_config"]["task"] == "two-step" and len(m["steps_ci95"]) == 2
    assert m["step_success"] == [sum(e["steps_done"] >= k for e in m["episodes"]) for k in (1, 2)]
    assert all(e["n_steps"] == 2 and e["steps_done"] in (0, 1, 2) for e in m["episodes"])
    assert "step 1 " in capsys.readouterr().out
    demos = train.load_or_collect_demos(train.sim_config(small_cfg(), train.TrainConfig(
        task="two-step")), train.TrainConfig(cache=str(tmp_path / "cache"), demos=3, log_every=100))
    assert all("then" in str(t) or "first" in str(t) or "both" in str(t) or "and" in str(t)
               for t in demos["instructions"]), demos["instructions"]
    assert train.main(["--eval-only", str(tmp_path / "two" / "checkpoint.pt"), "--out",
                       str(tmp_path / "two"), *EVAL_FLAGS]) == 0
    folder = tmp_path / "two" / "eval-seed10000000-n2-eval-steps20"
    assert len(json.loads((folder / "metrics.json").read_text())["steps_ci95"]) == 2
    # one step reports its success alone
    assert "step 1 " not in train.summary({**m, "steps_ci95": m["steps_ci95"][:1]})


def test_two_step_defaults_to_its_own_vlm_unless_a_flag_says_otherwise():
    """--task two-step reads docs/tinyvlm-two-L{layers}.pt with film_words=attention for 7000
    steps, in train.py, study.py and pretrain.py alike (pretrain.py: FiLM's words alone); a flag
    given wins; pick-place keeps its own."""
    def train_parse(*argv):
        cfg, tcfg, _ = train.parse(train.build_parser().parse_args(list(argv)))
        return cfg.film_words, tcfg.vlm_checkpoint, tcfg.steps
    assert train_parse("--task", "two-step") == ("attention", "docs/tinyvlm-two-L{layers}.pt", 7000)
    assert train_parse() == ("mean", "docs/tinyvlm-L{layers}.pt", 3500)
    assert train_parse("--task", "two-step", "--set", "film_words=mean", "--vlm-checkpoint",
                       "docs/tinyvlm-L4.pt", "--steps", "20") == ("mean", "docs/tinyvlm-L4.pt", 20)
    cfg, tcfg, _ = study.parse(study.build_parser().parse_args(["--task", "two-step"]))
    assert (cfg.film_words, tcfg.vlm_checkpoint, cfg.layers) == (
        "attention", "docs/tinyvlm-two-L{layers}.pt", 8)
    assert sorted(study.command_flags(cfg, tcfg)) == sorted(
        ["--layers", "8", "--out", "runs/study", "--task", "two-step"])  # the defaults unsaid
    cfg, tcfg, _ = study.parse(study.build_parser().parse_args(
        ["--task", "two-step", "--steps", "3500", "--set", "film_words=mean",
         "--vlm-checkpoint", "docs/tinyvlm-L{layers}.pt"]))  # each as pick-place's default
    command = study.command_flags(cfg, tcfg)  # a study's record: the flags that reproduce it
    parsed = train.build_parser().parse_args(command)
    assert plumbing.configs_from_args(parsed, (LiraConfig.tiny(), train.TrainConfig.tiny()),
                                      train.TASK_DEFAULTS[parsed.task]) == (cfg, tcfg), command
    _, tcfg, _ = study.parse(study.build_parser().parse_args(["--task", "two-step", "--smoke"]))
    assert tcfg.steps == study.SMOKE["steps"]  # --smoke's steps, not the task's
    cfg, tcfg, _ = pretrain.parse(pretrain.build_parser().parse_args(["--task", "two-step"]))
    assert (cfg.film_words, tcfg.out) == ("attention", "runs/vlm-two-L4")
    with pytest.raises(FileNotFoundError, match="python pretrain.py --task two-step --layers 6 "
                       "writes one .then --vlm-checkpoint runs/vlm-two-L6/vlm.pt"):
        train.parse(train.build_parser().parse_args(["--task", "two-step", "--layers", "6"]))


def test_probe_scenes_after_step_1_hold_the_second_cube_in_progress():
    """pretrain.probe_scenes(.., 1): the frame where the expert has just put the first cube on the
    plate; its target, and the xy probed, is the second cube named."""
    obs, xy, cubes, named = pretrain.probe_scenes(SIM_TWO, 2, 1)
    env = sim.PickPlaceEnv(SIM_TWO)
    for j in range(2):
        env.reset(seed=sim.VQA_SEED + sim.VQA_PROBE + j)
        assert sim.COLORS[named[j]] == env.targets[1], (j, env.targets)
        assert np.allclose(xy[j], cubes[j, named[j]], atol=1e-6)
    first = pretrain.probe_scenes(SIM_TWO, 2)[3]
    assert [sim.COLORS[k] for k in first] != [sim.COLORS[k] for k in named]


def test_a_two_step_study_reports_step_1_paired_beside_step_2():
    """study_stats pools Step 1 from each run's nominal_steps and pairs it by seed and episode,
    as it pairs the nominal success (Step 2)."""
    def run(config, seed, steps):
        return {"config": config, "seed": seed, "nominal_steps": steps,
                "nominal_outcomes": "".join("1" if c == "2" else "0" for c in steps),
                "nominal": {"successes": steps.count("2"), "episodes": len(steps)},
                "perturbed": {}, "perturbed_outcomes": {}, "grounding": None}
    records = [run("one-to-one", 0, "0112"), run("one-to-one", 1, "2200"),
               run("lira", 0, "2212"), run("lira", 1, "2100")]
    stats = study.study_stats(records, ["one-to-one", "lira"])
    assert stats["one-to-one"]["step1"][:2] == [5, 8] and stats["lira"]["step1"][:2] == [6, 8]
    assert stats["lira"]["step1_per_seed"] == [1.0, 0.5]
    diff = stats["lira"]["diff_step1"]
    assert diff[0] == pytest.approx(1 / 8) and diff[3] == 2, diff  # (6 - 5) / 8, 2 paired seeds
    assert stats["lira"]["nominal"][:2] == [4, 8]
    text = study.format_study(stats)
    assert "| lira | 6/8 = 75.0 [" in text and "Step 2 (both cubes on the plate)" in text
    one_step = [{k: v for k, v in r.items() if k != "nominal_steps"} for r in records]
    assert "step1" not in study.study_stats(one_step, ["one-to-one", "lira"])["lira"]
    assert "Step 1" not in study.format_study(study.study_stats(one_step, ["lira"]))


def test_eval_only_of_a_missing_checkpoint_exit_2(tmp_path, capsys):
    assert train.main(["--eval-only", "/nonexistent/ckpt.pt", "--out", str(tmp_path)]) == 2
    one_line_error(capsys, "no such checkpoint")


def test_evaluation_records_how_far_each_failure_got(trained):
    m = json.loads((trained / "run" / "metrics.json").read_text())
    failed = [e for e in m["episodes"] if not e["success"]]
    expect = {st: sum(e["best_stage"] == st for e in failed) for st in sim.STAGES[:-1]}
    expect["hand_at_another_cube"] = sum(e["nearest_cube_at_end"] != e["target"] for e in failed)
    expect["other_cube_on_plate"] = sum(any(c != e["target"] for c in e["on_plate_at_end"])
                                        for e in failed)  # one step: any cube but the named one
    expect["cube_off_table"] = sum(bool(e["off_table_at_end"]) for e in failed)
    assert m["failures_by_stage"] == expect, (m["failures_by_stage"], expect)
    assert sum(expect[st] for st in sim.STAGES[:-1]) == m["n_episodes"] - m["n_success"]
    assert all(e["nearest_cube_at_end"] in sim.COLORS for e in m["episodes"])


# ---------------------------------------------------------------------------------------------
# The command line and its refusals (before any work, exit 2, one line naming the flag)
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("extra,needle", [
    (["--routing", "diagonal"], "--routing diagonal: expected one of one-to-one, lira, "),
    (["--radius", "-1"], "--radius -1: expected an integer >= 0"),
    (["--eval-seed", "0"], "overlap"),
    (["--eval-seed", "-5"], "--eval-seed -5: expected an integer >= 0"),
    (["--device", "cuda"], "--device cuda: expected one of"),
    (["--device", "foo"], "--device foo: expected one of"),
    (["--set", "ckpt_every=0"], "--set ckpt_every=0: expected an integer >= 1"),
    (["--set", "keypoints=-1"], "--set keypoints=-1: expected an integer >= 0"),
    (["--set", "mlp_hidden=-1"], "--set mlp_hidden=-1: expected an integer >= 1"),
    (["--set", "stem_channels=0"], "--set stem_channels=(0,): expected positive integers"),
    (["--threads", "-1"], "--threads -1: expected an integer in [0, "),
    (["--threads", str((os.cpu_count() or 1) + 1)], "--threads"),
    (["--eval-episodes", "0"], "--eval-episodes 0: expected an integer >= 1"),
    (["--demo-noise", "-1"], "--demo-noise -1.0: expected a number in [0, 1.0]"),
    (["--demo-noise", "1e300"], "--demo-noise 1e+300: expected a number in [0, 1.0]"),
    (["--set", f"max_words={sim.MAX_INSTRUCTION_WORDS - 1}"],
     f"--set max_words={sim.MAX_INSTRUCTION_WORDS - 1}: expected at least"),
    (["--set", "weight_decay=nan"], "--set weight_decay=nan: expected a finite number"),
    (["--set", "colour=red"], "--set colour=red: expected NAME=VALUE"),
    (["--set", "routing=lira"], "the others have their own flags"),
    (["--set", "warmup=x"], "--set warmup=x: expected an integer, e.g. warmup=100"),
    (["--lr", "inf"], "--lr inf: expected a finite number"),
    (["--lr", "0"], "--lr 0.0: expected a number > 0"),
    (["--steps", "x"], "--steps x: expected an integer"),
    (["--lira-queries", "all"], "--lira-queries all: expected one of frozen, tuned, fresh"),
    (["--seed", "100000000000000000000"], "--seed 100000000000000000000: expected an integer <="),
    (["--n-action-steps", "9"], "--n-action-steps 9: expected at most the chunk length"),
    (["--eval-only", __file__, "--set", "width=64"], "--set width"),
    (["--resume", "/nonexistent/ckpt.pt"], "--resume /nonexistent/ckpt.pt: no checkpoint"),
    (["--out", "/proc/lira-run"], "--out /proc/lira-run: cannot create a folder in /proc"),
    (["--study"], "--study"),
])
def test_bad_flags_refused_before_any_demo(tmp_path, capsys, extra, needle):
    assert train.main(small_args(tmp_path, "bad", *extra)) == 2
    one_line_error(capsys, needle)
    assert not (tmp_path / "cache").exists(), "demos were collected before the check"
    assert not (tmp_path / "bad").exists(), "the run folder was made before the check"


def test_errors_name_the_flag_in_one_phrasing(tmp_path, capsys):
    """An int field refused by LiraConfig and one refused by TrainConfig read alike; argparse
    knows the fixed choices; the usage line is conventional."""
    for flag, value in (("--layers", "0"), ("--steps", "-1")):
        assert train.main(small_args(tmp_path, "bad", flag, value)) == 2
        one_line_error(capsys, f"{flag} {value}: expected an integer >= 1")
    parser = train.build_parser()
    for flag, choices in (("--routing", tuple(lira.ROUTINGS)), ("--bridge", lira.BRIDGE_FORMS),
                          ("--vlm", train.VLM_MODES), ("--lira-queries", train.QUERY_MODES)):
        assert tuple(parser._option_string_actions[flag].choices) == choices, flag
    assert parser.format_usage().startswith("usage: train.py [-h] [--FLAG VALUE ...]")


def test_resume_of_a_missing_checkpoint_is_refused_before_the_folders_lock(tmp_path, capsys):
    """--resume names its missing file even while another run holds --out's lock (the lock is
    not even asked for)."""
    (tmp_path / "busy").mkdir()
    proc = hold_lock(tmp_path / "busy" / ".lock")
    try:
        assert train.main(small_args(tmp_path, "busy", "--resume", str(tmp_path / "no.pt"))) == 2
        one_line_error(capsys, f"--resume {tmp_path / 'no.pt'}: no checkpoint")
        assert train.main(small_args(tmp_path, "busy", "--resume")) == 2  # OUT/checkpoint.pt
        one_line_error(capsys, "--resume: no checkpoint", "checkpoint.pt to continue")
    finally:
        proc.kill(), proc.wait()


def test_the_committed_vlm_is_found_from_any_folder(tmp_path, monkeypatch):
    """The default --vlm-checkpoint is the repository's docs/tinyvlm-L{layers}.pt, whatever the
    working directory; a path given on the command line is the user's, relative to theirs."""
    monkeypatch.chdir(tmp_path)
    payload = train.vlm_payload(train.TrainConfig.tiny(), LiraConfig.tiny())
    assert payload["path"] == os.path.join(ROOT, "docs", "tinyvlm-L4.pt")
    with pytest.raises(FileNotFoundError, match="--vlm-checkpoint docs/tinyvlm-L4.pt: no such"):
        train.vlm_payload(train.TrainConfig.tiny(vlm_checkpoint="docs/tinyvlm-L4.pt"),
                          LiraConfig.tiny())


def test_bad_output_paths_refused(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    for flag, path in (("--out", afile), ("--out", afile / "sub"), ("--cache", afile)):
        args = SMALL_FLAGS + ["--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "o"), flag, str(path)]
        assert train.main(args) == 2
        one_line_error(capsys, "is a file")
    assert afile.read_text() == "keep me"


TRAIN_REFUSED = [  # (flags, a flag the refusal names): each combination would ignore that flag
    (["--eval-only", __file__, "--resume"], "--resume"),
    (["--eval-only", __file__, "--steps", "5"], "--steps"),
    (["--eval-only", __file__, "--demos", "5"], "--demos"),
    (["--eval-only", __file__, "--lr", "0.1"], "--lr"),
    (["--eval-only", __file__, "--seed", "1"], "--seed"),
    (["--eval-only", __file__, "--layers", "8"], "--layers"),
    (["--routing", "global", "--radius", "2"], "--radius"),
]
TRAIN_READ = [  # combinations whose every flag is read
    ["--eval-only", "x.pt", "--tiny", "--eval-episodes", "3", "--threads", "1", "--device", "cpu"],
    ["--resume", "--radius", "2", "--steps", "5"],
    ["--routing", "lira", "--radius", "2"],
    ["--set", "image_size=32", "--set", "chunk=8"],
]


@pytest.mark.parametrize("extra,needle", TRAIN_REFUSED)
def test_train_refuses_a_flag_its_mode_would_ignore(tmp_path, capsys, extra, needle):
    assert train.main(extra + ["--out", str(tmp_path / "o"), "--cache", str(tmp_path / "c")]
                      if "--eval-only" not in extra else extra + ["--out", str(tmp_path / "o")]) == 2
    one_line_error(capsys, needle, "would be ignored")
    assert not (tmp_path / "o").exists() and not (tmp_path / "c").exists()


@pytest.mark.parametrize("argv", TRAIN_READ)
def test_train_accepts_combinations_whose_every_flag_is_read(argv):
    args = train.build_parser().parse_args(argv)
    plumbing.refuse_ignored(args, train.mode_rules(args))


# ---------------------------------------------------------------------------------------------
# Reliability: one run per folder, signals, failed writes
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["run", "eval-only"])
def test_a_second_run_into_a_folder_in_use_is_refused(trained, tmp_path, capsys, mode):
    """A live process holds OUT/.lock: the run is refused before any work, naming the folder,
    and leaves the lock to its holder."""
    folder = tmp_path / "busy"
    args = small_args(tmp_path, "busy")
    if mode == "eval-only":
        args = ["--eval-only", str(trained / "run" / "checkpoint.pt"), "--out", str(folder), *EVAL_FLAGS]
        folder = folder / "eval-seed10000000-n2-eval-steps20"
    folder.mkdir(parents=True)
    holder = hold_lock(folder / ".lock")
    try:
        assert train.main(args) == 2
        one_line_error(capsys, str(folder), "in use by another lira run")
        assert sorted(p.name for p in folder.iterdir()) == [".lock"] and not lock_is_free(folder / ".lock")
    finally:
        holder.kill(), holder.wait()
    assert not (tmp_path / "cache").exists(), "demos were collected before the refusal"


def test_a_dead_runs_lock_is_taken_over(trained, tmp_path):
    """The lock of a run that was killed (SIGKILL: no clean-up ran) does not stop a run."""
    out = tmp_path / "stale"
    out.mkdir()
    holder = hold_lock(out / ".lock")
    holder.kill(), holder.wait()
    args = SMALL_FLAGS + ["--cache", str(trained / "cache"), "--out", str(out), "--steps", "2",
                          "--eval-episodes", "1"]
    assert train.main(args) == 0
    assert (out / "metrics.json").exists() and lock_is_free(out / ".lock")


PHASES = {  # phase -> (extra flags, the output line that shows it started, what is on disk)
    "demos": (["--demos", "60", "--workers", "2", "--set", "log_every=0.5"],  # a chunk collected
              lambda line: bool(re.match(r"\[demos\] \d+/60 ", line)),
              "no checkpoint had been written yet"),
    "train": (["--steps", "100000", "--set", "log_every=0.5"],  # a line after the step-3 checkpoint
              lambda line: bool(re.match(r"\[train\] .* step ([4-9]|\d\d+)/", line)),
              "the last complete checkpoint is intact"),
    "eval": (["--eval-episodes", "5000", "--set", "log_every=0.3"], "/5000 success",
             "no results were written"),
}
PHASES["train-2-procs"] = (PHASES["train"][0] + ["--procs", "2"], *PHASES["train"][1:])


@pytest.mark.parametrize("phase,sig,code,word", [
    ("demos", signal.SIGINT, 130, "interrupted"), ("demos", signal.SIGTERM, 143, "terminated"),
    ("train", signal.SIGINT, 130, "interrupted"), ("train", signal.SIGTERM, 143, "terminated"),
    ("train-2-procs", signal.SIGINT, 130, "interrupted"),
    ("train-2-procs", signal.SIGTERM, 143, "terminated"), ("eval", signal.SIGTERM, 143, "terminated")])
def test_ctrl_c_and_sigterm_in_every_phase(trained, tmp_path, capsys, phase, sig, code, word):
    """Ctrl-C (130) and SIGTERM (143), each sent once the phase has started: one line saying
    what is on disk, no traceback, no process left (demo workers included), no lock left, no
    partial cache; while training, a second run into the same folder is refused."""
    extra, marker, on_disk = PHASES[phase]
    cache = tmp_path / "cache" if phase == "demos" else trained / "cache"
    out = tmp_path / "run"
    cmd = [sys.executable, "train.py", *SMALL_FLAGS, "--cache", str(cache), "--out", str(out),
           "--threads", "1", *extra]  # two threads are slower for this model, and spin
    if phase == "eval":
        out = tmp_path / "ev" / "eval-seed10000000-n5000"
        cmd = [sys.executable, "train.py", "--eval-only", str(trained / "run" / "checkpoint.pt"),
               "--set", "eval_batch=2", "--eval-steps", "20", "--out", str(tmp_path / "ev"),
               "--threads", "1", *extra]

    def second_run(proc):
        if phase.startswith("train"):
            assert train.main(SMALL_FLAGS + ["--cache", str(cache), "--out", str(out)]) == 2
            one_line_error(capsys, str(out), "in use by another lira run")

    rc, stdout, err = interrupt_when(cmd, marker, sig, second_run)
    assert rc == code, (rc, err[-2000:])
    assert err.strip().splitlines()[-1].startswith(f"train.py: {word}; {on_disk}"), err[-2000:]
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err[-2000:]
    assert lock_is_free(out / ".lock"), "the run folder is still locked"
    assert all(lock_is_free(p) for p in cache.glob("*.lock")) and not list(cache.glob("*.tmp")), \
        list(cache.iterdir())
    if phase == "demos":
        assert not list(cache.glob("*.npz")), "a partial cache was left"
    if phase.startswith("train"):
        assert str(out / "checkpoint.pt") in err, err
        _, payload = lira.load_checkpoint(str(out / "checkpoint.pt"))  # complete and loadable
        assert payload["step"] >= 3 and payload["step"] % 3 == 0, payload["step"]
    if phase == "eval":
        assert not (out / "metrics.json").exists()


def full_disk(monkeypatch, module, name, when=lambda *a, **k: True):
    """Make module.name raise ENOSPC (a full disk) on the calls for which when(*args) holds."""
    real = getattr(module, name)

    def write(*args, **kw):
        if when(*args, **kw):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(*args, **kw)
    monkeypatch.setattr(module, name, write)


def test_full_disk_while_saving_a_checkpoint(trained, capsys, monkeypatch):
    """The step-6 checkpoint cannot be written: exit 1, one line naming the file, the full
    disk and what is on disk; the step-3 checkpoint stays intact and loadable."""
    full_disk(monkeypatch, torch, "save",
              lambda obj, *a, **k: isinstance(obj, dict) and obj.get("step") == 6)
    out = trained / "full"
    assert train.main(small_args(trained, "full")) == 1
    ckpt = str(out / "checkpoint.pt")
    one_line_error(capsys, f"cannot write the checkpoint {ckpt}", "disk is full",
                   f"the last complete checkpoint is intact ({ckpt})")
    _, payload = lira.load_checkpoint(ckpt)
    assert payload["step"] == 3
    assert unlocked_files(out) == ["checkpoint.pt"], sorted(out.iterdir())


def test_full_disk_while_writing_the_metrics(trained, capsys, monkeypatch):
    """Every write into a file named metrics.json* (its temp file) fails as on a full disk:
    exit 1, one line naming metrics.json; no temp file left; the checkpoint is intact."""
    real_open = open

    class FullFile:
        def __init__(self, f):
            self.f = f

        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    def full_open(file, mode="r", *args, **kw):
        f = real_open(file, mode, *args, **kw)
        return FullFile(f) if "metrics.json" in str(file) and "w" in mode else f
    monkeypatch.setattr("builtins.open", full_open)
    out = trained / "full-metrics"
    assert train.main(small_args(trained, "full-metrics", "--steps", "3", "--eval-episodes", "1")) == 1
    monkeypatch.undo()
    one_line_error(capsys, str(out / "metrics.json"), "disk is full",
                   "the last complete checkpoint is intact")
    assert unlocked_files(out) == ["checkpoint.pt", "loss.csv", "rollout.gif"]
    assert lira.load_checkpoint(str(out / "checkpoint.pt"))[1]["step"] == 3


def test_full_disk_while_caching_demos(tmp_path, capsys, monkeypatch):
    full_disk(monkeypatch, np, "savez")
    assert train.main(small_args(tmp_path)) == 1
    path = small_cache_path(tmp_path / "cache")
    one_line_error(capsys, f"cannot write the demo cache {path}", "disk is full",
                   "no checkpoint had been written yet")
    assert unlocked_files(tmp_path / "cache") == [], "a partial cache, temp file or held lock was left"
    assert lock_is_free(tmp_path / "run" / ".lock")


# ---------------------------------------------------------------------------------------------
# The pretrained VLM stand-in: pretrain.py, then --vlm cached
# ---------------------------------------------------------------------------------------------

PT_FLAGS = flags(pretrain, **{k: v for k, v in SMALL.items() if k in pretrain.READS}, vqa_scenes=3, vqa_steps=6, vqa_batch=4, vqa_eval=12,
                 workers=1, warmup=2, ckpt_every=3, log_every=100)


def pretrain_args(tmp, out, *extra):
    return [*PT_FLAGS, "--cache", str(tmp / "cache"), "--out", str(tmp / out),
            *extra]


@pytest.fixture(scope="module")
def pretrained_vlm(tmp_path_factory):
    """A SMALL VLM pretrained for 6 steps: tmp/vlm/vlm.pt, its scenes in tmp/cache."""
    tmp = tmp_path_factory.mktemp("pretrain")
    assert pretrain.main(pretrain_args(tmp, "vlm")) == 0
    return tmp


def test_pretraining_is_deterministic_resumable_and_reports_every_question_type(pretrained_vlm):
    tmp = pretrained_vlm
    report = json.loads((tmp / "vlm" / "vqa.json").read_text())
    acc = report["accuracy"]
    assert set(acc) == set(pretrain.QUESTION_TYPES) and sum(acc[k]["n"] for k in acc) == 12
    assert all(len(acc[k]["layers"]) == 4 and acc[k]["prior_cm"] > 0 for k in acc)
    assert len(report["probe"]["layers"]) == 4
    assert pretrain.main(pretrain_args(tmp, "again")) == 0
    assert pretrain.main(pretrain_args(tmp, "half", "--vqa-steps", "3")) == 0
    assert pretrain.main(pretrain_args(tmp, "half", "--resume")) == 0  # 3 -> 6 steps
    vlm = {r: torch.load(tmp / r / "vlm.pt", weights_only=True) for r in ("vlm", "again", "half")}
    for r in ("again", "half"):
        assert vlm[r]["state_dict"].keys() == vlm["vlm"]["state_dict"].keys()
        assert all(torch.equal(v, vlm[r]["state_dict"][k])
                   for k, v in vlm["vlm"]["state_dict"].items()), r
        assert read_losses(tmp / r) == read_losses(tmp / "vlm"), r
    assert vlm["vlm"]["state_dict"]["layers.0.attn.qkv.weight"].dtype == torch.float16
    assert "query.tokens" in vlm["vlm"]["state_dict"]  # the LIRA Queries are pretrained too


def test_the_answer_is_the_bins_of_the_places_named_at_every_layer():
    """The first place is the one asked about; the second, the plate, counts for the
    instruction only (which names it); one cross entropy per layer, added."""
    cfg = LiraConfig.tiny(**SMALL)
    demos = {"agentview": np.zeros((2, 32, 32, 3), np.uint8), "wrist": np.zeros((2, 32, 32, 3), np.uint8),
             "lengths": np.array([2]), "privileged": np.array([[0, 0, 0, 0.1, 0.02, 0]] * 2, np.float32)}
    qs = [("cube", "where does the red cube sit", np.array([0.05, -0.1])),
          ("instruction", "put the red cube on the plate", np.array([0.0, 0.0]))]
    b = pretrain.QuestionSet(demos, cfg).batch((np.array([0, 1]), qs))
    ids = [lira.VOCAB_INDEX[w] for w in "where does the red cube sit".split()]
    assert b["words"][0, :6].tolist() == ids and b["words"][0, 6:].eq(0).all()
    assert b["targets"].tolist() == [[21, 6], [16, 16]]  # (0.05 + 0.16) / 0.01, (-0.1 + 0.16) / 0.01
    assert b["plate"].tolist() == [[26, 18]] * 2 and b["names_plate"].tolist() == [False, True]
    torch.manual_seed(0)
    model = pretrain.GroundingModel(cfg)
    logits = model.logits(b)
    assert logits.shape == (2, cfg.layers, 2, 2, pretrain.BINS)
    loss, _ = model(b)
    ce = lambda lg, t: torch.nn.functional.cross_entropy(lg, t)  # the two axes' mean
    want = sum(ce(logits[0, l, 0], b["targets"][0]) + ce(logits[1, l, 0], b["targets"][1])
               + ce(logits[1, l, 1], b["plate"][1]) for l in range(cfg.layers)) / 2
    assert torch.allclose(loss, want, atol=1e-5)
    places = model.places(b)  # (B, L, 2, 2) m
    assert places.shape == (2, cfg.layers, 2, 2)
    assert torch.allclose(places, torch.from_numpy(pretrain.bin_centres(logits.argmax(-1).numpy())))


def test_ridge_probe_reads_a_layer_that_holds_the_cube_and_not_one_that_does_not():
    """Layer 0's features hold the named cube's xy (linearly mixed, plus noise), layer 1's are
    noise: the probe finds the cube from layer 0 to a few mm and never the wrong cube, and
    from layer 1 does no better than guessing the mean."""
    rng = np.random.default_rng(0)
    n, fit = 400, 300
    cubes = rng.uniform(-0.12, 0.12, (n, 3, 2))
    named = rng.integers(3, size=n)
    xy = cubes[np.arange(n), named]  # (n, 2)
    mix = rng.normal(size=(2, 16))
    feats = np.stack([xy @ mix + 1e-3 * rng.normal(size=(n, 16)), rng.normal(size=(n, 16))], 1)
    p = pretrain.ridge_probe(torch.tensor(feats), xy, cubes, named, fit)
    assert p["frames"] == 100 and len(p["layers"]) == 2
    assert p["layers"][0]["median_cm"] < 0.5 and p["layers"][0]["wrong_cube"] == 0
    assert p["layers"][1]["median_cm"] > 0.8 * p["mean_cm"] > 0
    assert p["layers"][1]["wrong_cube"] > 0.3


def action_args(pretrained_vlm, tmp_path, out, *extra):
    vlm = [] if "scratch" in extra else ["--vlm-checkpoint", str(pretrained_vlm / "vlm" / "vlm.pt")]
    return (SMALL_FLAGS + vlm + ["--cache", str(pretrained_vlm / "cache"), "--out",
                                 str(tmp_path / out), *extra])


def test_cached_vlm_stays_the_pretrained_one_and_routing_adds_no_parameter(pretrained_vlm,
                                                                          tmp_path):
    """cached: the VLM's weights and its LIRA Queries stay the pretrained ones (the decoder
    trains); scratch: the VLM trains too. Routing adds no parameters in either."""
    start = torch.load(pretrained_vlm / "vlm" / "vlm.pt", weights_only=True)["state_dict"]
    params = {}
    for mode in ("cached", "scratch"):
        for routing in ("lira", "one-to-one"):
            out = f"{mode}-{routing}"
            assert train.main(action_args(pretrained_vlm, tmp_path, out, "--vlm", mode,
                                          "--routing", routing)) == 0
            params[out] = json.loads((tmp_path / out / "metrics.json").read_text())["parameters"]
        assert params[f"{mode}-lira"] == params[f"{mode}-one-to-one"], mode
    policy, _ = lira.load_checkpoint(str(tmp_path / "cached-lira" / "checkpoint.pt"))
    vlm = policy.vlm.state_dict()
    assert all(torch.equal(vlm[k], v.float()) for k, v in start.items())
    assert not torch.equal(policy.vlm.query.tokens, make_policy(policy.cfg).vlm.query.tokens)


@pytest.mark.parametrize("extra,needle", [
    (["--vlm", "cached", "--set", "max_words=15"], "max_words"),
    (["--vlm", "cached", "--set", "film_words=attention"],
     "film_words: checkpoint mean, policy attention (--set film_words=mean fits it)"),
    (["--vlm", "cached", "--vlm-checkpoint", "nowhere.pt"], "nowhere.pt"),
    (["--vlm", "frozen"], "--vlm frozen: expected one of cached, scratch"),
    (["--lora-rank", "2"], "--lora-rank"),
    (["--vlm", "cached", "--layers", "6", "--vlm-checkpoint", "docs/tinyvlm-L{layers}.pt"],
     "pretrain.py --layers 6"),
    (["--vlm", "pretrained"], "--vlm pretrained: expected one of cached, scratch"),
    (["--vqa-steps", "5"], "--vqa-steps"),
])
def test_bad_vlm_flags_refused_before_any_demo(pretrained_vlm, tmp_path, capsys, extra, needle):
    args = action_args(pretrained_vlm, tmp_path, "bad", *extra)
    args[args.index("--cache") + 1] = str(tmp_path / "cache")
    assert train.main(args) == 2
    one_line_error(capsys, needle)
    assert not (tmp_path / "cache").exists() and not (tmp_path / "bad").exists()


def test_a_vlm_of_another_vocabulary_is_refused_in_one_line(pretrained_vlm, tmp_path, capsys):
    payload = torch.load(pretrained_vlm / "vlm" / "vlm.pt", weights_only=True)
    payload["state_dict"]["word_embed.weight"] = payload["state_dict"]["word_embed.weight"][:-1]
    torch.save(payload, tmp_path / "old.pt")
    args = action_args(pretrained_vlm, tmp_path, "bad", "--vlm", "cached", "--vlm-checkpoint",
                       str(tmp_path / "old.pt"))
    assert train.main(args) == 2
    one_line_error(capsys, "old.pt", "vocabulary")


@pytest.mark.parametrize("extra,needle", [
    (["--set", "max_words=10"], "max_words"), (["--set", "film=maybe"], "film"),
    (["--steps", "5"], "--steps"), (["--vlm", "cached"], "--vlm"),
    (["--vqa-steps", "0"], "--vqa-steps 0: expected an integer >= 1"),
    (["--vqa-scenes", "50001"], "--vqa-scenes 50001: expected an integer in [1, 50000]"),
    (["--vqa-lr", "0"], "--vqa-lr 0.0: expected a number > 0"),
    (["--resume", "x.pt"], "x.pt")])
def test_bad_pretrain_flags_refused_before_any_work(tmp_path, capsys, extra, needle):
    assert pretrain.main(pretrain_args(tmp_path, "bad", *extra)) == 2
    one_line_error(capsys, needle)
    assert not (tmp_path / "cache").exists() and not (tmp_path / "bad").exists()


def test_ctrl_c_in_pretraining_then_resume(pretrained_vlm, tmp_path):
    out = tmp_path / "pt"
    cmd = [sys.executable, "pretrain.py", *pretrain_args(pretrained_vlm, "x"), "--threads", "1",
           "--vqa-steps", "100000", "--set", "log_every=0.5"]
    cmd[cmd.index("--out") + 1] = str(out)
    rc, _, err = interrupt_when(cmd, lambda line: bool(re.match(
        r"\[train\] .* step ([4-9]|\d\d+)/", line)), signal.SIGINT)
    assert rc == 130 and "add --resume to continue" in err, err[-2000:]
    assert lock_is_free(out / ".lock")
    step = torch.load(out / "checkpoint.pt", weights_only=True)["step"]
    args = pretrain_args(pretrained_vlm, "x", "--vqa-steps", str(step + 3), "--resume")
    args[args.index("--out") + 1] = str(out)
    assert pretrain.main(args) == 0
    assert read_losses(out)[-1][0] == step + 3


@pytest.mark.parametrize("name", ["tinyvlm-L4", "tinyvlm-L8", "tinyvlm-two-L4", "tinyvlm-two-L8"])
def test_committed_vlm_checkpoint_fits_today_and_answers_held_out_questions(tmp_path, name):
    """docs/NAME.pt: at most 2 MB, loads strictly into today's TinyVLM (its LIRA Queries
    included), and places the instruction's cube of 240 held-out questions of its task as well
    as it did when it was written (its best layer's median error within 0.5 cm of the recorded
    one)."""
    path = os.path.join(ROOT, "docs", f"{name}.pt")
    assert os.path.getsize(path) <= 2 * 2**20
    payload = lira.read_checkpoint(path, fmt=train.VLM_FORMAT)
    was = {"film_words": "mean", **payload["config"]}  # written before film_words existed
    cfg = LiraConfig(**{k: was[k] for k in train.VLM_FIELDS})  # what it fixes
    assert (payload.get("task", "pick-place") == "two-step") == ("two" in name)
    model = pretrain.GroundingModel(cfg)
    model.vlm.load_state_dict({k: v.float() for k, v in payload["state_dict"].items()}, strict=True)
    model.head.load_state_dict({k: v.float() for k, v in payload["head"].items()})
    sim_cfg = sim.SimConfig(image_size=cfg.image_size, task=payload.get("task", "pick-place"))
    held = sim.cached_demos(12, sim.VQA_SEED + sim.VQA_HELD_OUT, sim_cfg, 0.3, 1,
                            str(tmp_path / "cache"), None, lambda m: None)
    acc = pretrain.question_accuracy(model, held, 240, 1, torch.device("cpu"))
    best = min(m["median_cm"] for m in acc["instruction"]["layers"])
    recorded = min(m["median_cm"] for m in payload["accuracy"]["instruction"]["layers"])
    assert acc["instruction"]["n"] == 80 and best <= recorded + 0.5, (best, recorded)


# =============================================================================================
# study.py
# =============================================================================================

# ---------------------------------------------------------------------------------------------
# The study's runs: skipped when done, one process per run, the committed report
# ---------------------------------------------------------------------------------------------

def test_study_skips_finished_runs_and_refuses_another_config(tmp_path, capsys, monkeypatch):
    args = ["--smoke", "--configs", "last-layer", "--other-seeds", "0", "--levels", "1",
            "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "study")]
    assert study.main(args) == 0
    report = json.loads((tmp_path / "study" / "study.json").read_text())
    runs = {(r["config"], r["seed"]) for r in report["runs"]}
    assert runs == {("last-layer", 0)}
    for r in report["runs"]:
        assert r["command"].startswith("python train.py --tiny") and "--layers 8" in r["command"]
        trains, suite = r["command"].split(" && ")  # train.py trains, study.py --suite evaluates
        parsed = train.build_parser().parse_args(trains.split()[2:])  # it reproduces the run
        plumbing.refuse_ignored(parsed, train.mode_rules(parsed))
        cfg, tcfg = plumbing.configs_from_args(parsed, (LiraConfig.tiny(),
                                                              train.TrainConfig.tiny()))
        assert (cfg.routing, cfg.layers, tcfg.steps, tcfg.out) == (
            "last-layer", 8, 6, str(tmp_path / "study" / "last-layer-seed0")), r["command"]
        assert suite.startswith("python study.py --suite"), suite
        parsed = study.build_parser().parse_args(suite.split()[2:])
        plumbing.refuse_ignored(parsed, study.mode_rules(parsed))
        assert parsed.suite == os.path.join(tcfg.out, "checkpoint.pt") and parsed.levels == [1]
        assert (parsed.suite_episodes, parsed.eval_episodes) == (1, 2), suite
        assert set(r["perturbed"]) == set(sim.CATEGORIES) and len(r["attention_mass"]) == 8
        assert r["nominal"]["episodes"] == 2
    assert (tmp_path / "study" / "study.png").exists()
    assert (tmp_path / "study" / "attention-last-layer.png").exists()

    def no_training(*a, **k):
        raise AssertionError("a finished run was run again")
    monkeypatch.setattr(train, "run_one", no_training)
    capsys.readouterr()
    assert study.main(args) == 0
    assert capsys.readouterr().out.count("done earlier, skipped") == 1
    # a committed report is enough: the run folder may be gone (another machine, a new clone)
    shutil.rmtree(tmp_path / "study" / "last-layer-seed0")
    assert study.main(args) == 0
    assert capsys.readouterr().out.count("done earlier, skipped") == 1
    before = (tmp_path / "study" / "study.json").read_text()
    assert study.main(args + ["--steps", "7"]) == 2  # another recipe in the same folder
    one_line_error(capsys, "steps")
    assert (tmp_path / "study" / "study.json").read_text() == before


def test_study_side_by_side_skips_a_run_another_process_holds(tmp_path, capsys, monkeypatch):
    """Two studies in one folder: a run whose lock a live process holds is skipped, not run
    twice; a lock left by a dead process is taken over; no lock is left behind."""
    args = ["--smoke", "--configs", "last-layer", "--other-seeds", "0", "1", "--levels", "1",
            "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "study")]
    held, stale = tmp_path / "study" / "last-layer-seed0", tmp_path / "study" / "last-layer-seed1"
    held.mkdir(parents=True), stale.mkdir(parents=True)
    holder = hold_lock(held / "study-run.lock")  # alive, and not us
    dead = hold_lock(stale / "study-run.lock")
    dead.kill(), dead.wait()
    ran = []
    real = study.study_run
    monkeypatch.setattr(study, "study_run", lambda name, c, t, *a: ran.append(t.seed) or real(name, c, t, *a))
    assert study.main(args) == 0
    assert ran == [1], ran
    try:
        assert "another process is running it; skipped" in capsys.readouterr().out
        assert lock_is_free(stale / "study-run.lock") and not lock_is_free(held / "study-run.lock")
    finally:
        holder.kill(), holder.wait()
    report = json.loads((tmp_path / "study" / "study.json").read_text())
    assert {(r["config"], r["seed"]) for r in report["runs"]} == {("last-layer", 1)}


def test_study_run_cut_off_in_its_evaluation_is_evaluated_on_restart(tmp_path, capsys,
                                                                     monkeypatch):
    """Killed after its last checkpoint, before its record: the restart trains no step, only
    evaluates, and its record equals an uncut run's, training seconds included."""
    def args(out):
        return ["--smoke", "--configs", "last-layer", "--other-seeds", "0", "--levels", "1",
                "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / out)]
    assert study.main(args("whole")) == 0
    real = train.evaluate_and_report

    def killed(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(train, "evaluate_and_report", killed)
    assert study.main(args("cut")) == 130
    run = tmp_path / "cut" / "last-layer-seed0"
    assert (run / "checkpoint.pt").exists() and not (run / "study-record.json").exists()
    seconds = torch.load(run / "checkpoint.pt", weights_only=True)["train_s"]
    assert seconds > 0
    monkeypatch.setattr(train, "evaluate_and_report", real)
    monkeypatch.setattr(train, "train_step", lambda *a, **k: pytest.fail("a step was trained"))
    capsys.readouterr()
    assert study.main(args("cut")) == 0
    assert "resumed from step 6" in capsys.readouterr().out
    whole, cut = (json.loads((tmp_path / d / "last-layer-seed0" / "study-record.json")
                             .read_text()) for d in ("whole", "cut"))
    assert cut["train_s"] >= seconds
    for k in ("nominal_outcomes", "perturbed_outcomes", "gate", "attention_mass"):
        assert cut[k] == whole[k], k


COMMITTED_STUDIES = ("study.json", "study-pretrained/study.json", "study-frozen/study.json")


@pytest.mark.parametrize("name", COMMITTED_STUDIES)
def test_a_committed_study_names_the_commit_that_reproduces_it(name):
    """Each committed report records its commit, and its page says how to re-run it there:
    today's task differs (proprio (4,), the expert's gates), so today's code refuses to extend
    it, in one line that names what differs and that commit."""
    with open(os.path.join(ROOT, "docs", name)) as f:
        report = json.load(f)
    assert re.fullmatch(r"[0-9a-f]{40}", report["commit"]), report["commit"]
    page = "study-verdict.md" if name == "study.json" else "study-pretrained.md"
    text = open(os.path.join(ROOT, "docs", page)).read()
    assert f"git checkout {report['commit'][:12]}" in text, page
    cfg = LiraConfig.tiny()
    manifest = json.loads(json.dumps({**report["manifest"], "model": {**report["manifest"]["model"],
                                                                        "proprio_dim": cfg.proprio_dim}}))
    with pytest.raises(ValueError, match=rf"proprio_dim\).*commit {report['commit'][:12]}"):
        study.read_study_report(os.path.dirname(os.path.join(ROOT, "docs", name)), manifest)


# ---------------------------------------------------------------------------------------------
# The attention probe: where each PFB's routed attention goes
# ---------------------------------------------------------------------------------------------

def test_attention_mass_by_hand():
    # (B=1, heads=1, H=2, W*M+1 = 2*2+1): keys [layer 3: 2 keys; layer 4: 2 keys; E^p]
    w = torch.tensor([[[[0.1, 0.2, 0.3, 0.1, 0.3],
                        [0.3, 0.0, 0.1, 0.4, 0.2]]]])
    mass = study.attention_mass(w, [3, 4], M=2)
    # per-key means [0.2, 0.1, 0.2, 0.25, 0.25]: layer 3 = 0.3, layer 4 = 0.45, E^p = 0.25
    assert mass["layers"] == pytest.approx({3: 0.3, 4: 0.45}), mass
    assert mass["proprio"] == pytest.approx(0.25) and mass["total"] == pytest.approx(1.0), mass
    half = study.attention_mass(w / 2, [3, 4], M=2)  # a branch holding half of a joint softmax
    assert half["layers"] == pytest.approx({3: 0.15, 4: 0.225}), half
    assert half["proprio"] == pytest.approx(0.125) and half["total"] == pytest.approx(0.5), half
    with pytest.raises(ValueError, match="weights"):
        study.attention_mass(w, [3, 4, 5], M=2)


@pytest.mark.parametrize("form", ["separate", "joint"])
def test_attention_mass_of_recorded_weights(form):
    """study.routed_weights recomputes the softmax over [R~; E^p] that the reference computes
    from the block's own q and k (joint: that slice of the one softmax over [X; R~; E^p; T])."""
    cfg = make_cfg(bridge=form)
    torch.manual_seed(0)
    bridge = lira.BridgeAttention(cfg)
    with torch.no_grad():  # sharp, uneven logits, and the task keys open: far from uniform
        for layer in (bridge.q, bridge.kv_self, bridge.kv_query, bridge.kv_task):
            layer.weight.normal_(std=0.3)
        bridge.gate.fill_(0.8)
    inputs = bridge_inputs(cfg)  # cond: 2 layers' M queries + E^p
    with torch.no_grad():
        got = study.routed_weights(bridge, *inputs)
        _, ref = bridge_reference(bridge, *inputs, form)
    assert got.shape == ref.shape == (2, cfg.decoder_heads, cfg.chunk, 2 * cfg.queries + 1)
    spread = (ref.max(-1).values / ref.min(-1).values).min().item()
    assert spread > 2, spread  # not uniform: a wrong slice or key set would differ
    torch.testing.assert_close(got, ref, atol=1e-6, rtol=1e-5)
    mass = study.attention_mass(got, [1, 2], cfg.queries)
    total = ref.double().sum(-1).mean().item()  # 1 for the separate softmax, less for joint
    assert mass["total"] == pytest.approx(total, abs=1e-6), (mass, total)
    assert (total == pytest.approx(1.0)) == (form == "separate"), total


def test_attention_probe_shares():
    """AttentionProbe's per-PFB shares are attention_mass of every routed softmax of
    the forwards it saw (here two, of 3 and 1 frames), with tanh(g) of each gate."""
    cfg = small_cfg(layers=5)
    torch.manual_seed(0)
    policy = make_policy(cfg).eval()
    with torch.no_grad():  # uneven attention, and gates that differ per PFB
        for i, block in enumerate(policy.decoder.blocks):
            block.bridge.q.weight.normal_(std=0.5)
            block.bridge.kv_query.weight.normal_(std=0.5)
            block.bridge.gate.fill_(0.1 * (i + 1))
    probe = study.AttentionProbe(policy)
    seen = {i: [] for i in range(cfg.layers)}
    for i, block in enumerate(policy.decoder.blocks):
        block.bridge.register_forward_hook(
            lambda m, inp, out, i=i: seen[i].append(study.routed_weights(m, *inp)))
    policy.predict_chunk(fake_batch(cfg, 3))
    policy.predict_chunk(fake_batch(cfg, 1, seed=1))
    att = probe.close()
    assert att["frames"] == 4 and len(att["pfb"]) == 5
    for i, m in enumerate(att["pfb"]):
        layers = lira.routing_table(cfg)[i][1]
        ref = study.attention_mass(torch.cat(seen[i]), layers, cfg.queries)  # (4, heads, H, .)
        assert [int(l) for l in m["layers"]] == layers, (i, m["layers"])
        assert list(m["layers"].values()) == pytest.approx(list(ref["layers"].values()), abs=1e-9), (i, m, ref)
        assert m["proprio"] == pytest.approx(ref["proprio"], abs=1e-9), (i, m, ref)
        assert m["gate"] == pytest.approx(np.tanh(0.1 * (i + 1))), (i, m["gate"])
    assert all(len(b.bridge._forward_hooks) == 1 for b in policy.decoder.blocks)  # the probe's gone


# ---------------------------------------------------------------------------------------------
# Its statistics and tables, on known data
# ---------------------------------------------------------------------------------------------

def test_paired_bootstrap_on_known_data():
    same = {0: np.ones(40), 1: np.zeros(40)}
    assert study.paired_bootstrap(same, same)[:3] == (0.0, 0.0, 0.0)
    a = {s: np.zeros(50) for s in range(3)}
    b = {s: np.r_[np.ones(25), np.zeros(25)] for s in range(3)}
    b[9] = np.ones(50)  # a seed without a partner does not count
    d, lo, hi, n = study.paired_bootstrap(a, b)
    assert n == 3 and d == 0.5
    # 150 paired episodes, half improved: the normal approximation gives about +-0.08
    assert 0.38 < lo < 0.46 and 0.54 < hi < 0.62, (lo, hi)
    with pytest.raises(ValueError):
        study.paired_bootstrap({0: np.ones(3)}, {0: np.ones(4)})


def test_paired_compares_finished_runs_by_seed_and_episode(tmp_path, capsys):
    """study.py --paired: runs paired by training seed, episodes by episode seed (listed in
    another order in one run), the difference as paired_bootstrap gives it; bad folders refused."""
    def run(name, seed, wins, order=1, first=100, steps=4):
        (tmp_path / name).mkdir()
        episodes = [{"seed": first + e, "success": e < wins} for e in range(10)][::order]
        (tmp_path / name / "metrics.json").write_text(json.dumps(
            {"train_config": {"seed": seed, "n_action_steps": steps}, "episodes": episodes}))
        return str(tmp_path / name)
    base = [run("a0", 0, 2), run("a1", 1, 4)]
    other = [run("b1", 1, 8, order=-1), run("b0", 0, 5)]
    (tmp_path / "eval-only").mkdir()
    (tmp_path / "eval-only" / "metrics.json").write_text(json.dumps({"episodes": []}))
    assert study.main(["--paired", *base, "--against", *other]) == 0
    out = capsys.readouterr().out
    want = study.paired_bootstrap({0: [1.0] * 2 + [0.0] * 8, 1: [1.0] * 4 + [0.0] * 6},
                                  {0: [1.0] * 5 + [0.0] * 5, 1: [1.0] * 8 + [0.0] * 2})
    assert "0: 20 -> 50  1: 40 -> 80" in out and "over 2 seeds" in out, out
    assert f"{100 * want[0]:+.1f} points, 95% [{100 * want[1]:+.1f}, {100 * want[2]:+.1f}]" in out
    for args, needle in ((["--paired", *base], "go together"),
                         (["--paired", str(tmp_path), "--against", *other], "no metrics.json"),
                         (["--paired", base[0], base[0], "--against", *other], "two runs"),
                         (["--paired", base[0], "--against", other[0]], "same training seeds"),
                         (["--paired", *base, "--against", *other, run("b7", 7, 9)], "[0, 1]"),
                         (["--paired", base[1], "--against", run("c1", 1, 3, first=200)],
                          "training seed 1 were evaluated on other episode seeds"),
                         (["--paired", base[1], "--against", run("d1", 1, 3, steps=8)],
                          "n_action_steps 8"),
                         (["--paired", str(tmp_path / "eval-only"), "--against", *other],
                          "not a training run's"),
                         (["--paired", *base, "--against", *other, "--steps", "3"], "--steps")):
        assert study.main(args) == 2
        one_line_error(capsys, needle)


def test_beside_paper_tables_pool_what_ran_and_mark_the_rest():
    stats = {"one-to-one": {"seeds": [0, 1], "nominal": [190, 200, 0.9, 0.97],
                            "suite": [700, 1400, 0.47, 0.53]},
             "lira": {"seeds": [0], "nominal": [99, 100, 0.9, 1.0], "suite": None}}
    text = study.format_beside_paper(stats)
    window, budget = text.split("\n\n")
    rows = {line.split(" | ")[0].strip("| "): line.strip("|").split(" | ")[1:]
            for line in window.splitlines()[2:]}
    assert [x.strip() for x in rows["paper, LIBERO-Long"]] == ["95.4", "96.2", "97.6", "96.4", "93.7"]
    assert [x.strip() for x in rows["here, nominal (seeds)"]] == ["95.0 (2)", "-", "99.0 (1)", "-", "-"]
    assert [x.strip() for x in rows["here, suite average (seeds)"]] == ["50.0 (2)", "-", "-", "-", "-"]
    assert budget.splitlines()[0] == "| query budget | last-layer | last-layer-3M | lira |"
    assert "| here, nominal (seeds) | - | - | 99.0 (1) |" in budget


def test_attention_by_distance_on_a_known_case():
    # PFB 0 sees layers 0, 1; PFB 1 sees 0, 1, 2 (+ a far layer 3); shares with E^p sum to 1
    rec = {"config": "x", "attention_mass": [
        {"layers": {"0": 0.5, "1": 0.25}, "proprio": 0.25},
        {"layers": {"0": 0.1, "1": 0.2, "2": 0.3, "3": 0.3}, "proprio": 0.1}]}
    rows = study.attention_by_distance([rec, {**rec, "attention_mass": []}])
    matched, near, far, prop, seeds = rows["x"]
    assert seeds == 1
    assert matched == pytest.approx((0.5 + 0.2) / 2) and near == pytest.approx((0.25 + 0.4) / 2)
    assert far == pytest.approx(0.3 / 2) and prop == pytest.approx(0.35 / 2)
    assert matched + near + far + prop == pytest.approx(1.0)
    assert "| x | 0.35 | 0.33 | 0.15 | 0.17 | 1 |" in study.format_attention_by_distance(study.attention_by_distance([rec]))


# ---------------------------------------------------------------------------------------------
# The profiler
# ---------------------------------------------------------------------------------------------

def test_drift_and_inspect_follow_the_lira_queries(tmp_path):
    """study.py --drift: at step 0 the queries are their start (moved 0, R^(l) unchanged); a
    trained run's queries move. --inspect reads a checkpoint the same way, beside it."""
    out = tmp_path / "drift"
    assert study.main(["--smoke", "--drift", "0", "2", "--out", str(out), "--cache",
                       str(tmp_path / "cache")]) == 0
    rows = json.loads((out / "drift.json").read_text())["drift"]
    assert [r["step"] for r in rows] == [0, 2]
    L = study.presets(smoke=True)[0].layers  # the study's L unless --layers
    assert rows[0]["tokens_moved"] == 0 and rows[0]["kept"] == pytest.approx([1.0] * L)
    assert rows[1]["tokens_moved"] > 0 and len(rows[1]["probe_cm"]) == len(rows[1]["kept"]) == L
    assert train.main(small_args(tmp_path, "run")) == 0
    assert study.main(["--inspect", str(tmp_path / "run" / "checkpoint.pt")]) == 0
    r = json.loads((tmp_path / "run" / "inspect.json").read_text())
    assert r["tokens_moved"] > 0 and len(r["attention"]["pfb"]) == LiraConfig.tiny().layers


def test_profile_command_reports_every_part_and_times_the_loops_step(tmp_path, monkeypatch):
    """study.py --profile times train.train_step, the function the training loop calls: every
    step it times (5 warm-up + 2) and every step of the train() run after it go through it;
    the timed parts account for the measured step time."""
    calls, real = [], train.train_step
    monkeypatch.setattr(train, "train_step", lambda *a, **k: calls.append(1) or real(*a, **k))
    out = tmp_path / "prof"
    assert study.main(["--profile", "--smoke", "--profile-steps", "2", "--profile-demos", "1",
                       "--cache", str(tmp_path / "cache"), "--out", str(out)]) == 0
    assert len(calls) == 5 + 2 + 2, len(calls)
    prof = json.loads((out / "profile.json").read_text())
    split, step = prof["train_step"]["split_ms"], prof["train_step"]["ms_per_step"]
    parts = {k: v for k, v in split.items() if k != "other"}
    assert set(parts) == {"data", "vision", "vlm", "decoder", "heads+loss", "backward",
                          "optimizer"}, split
    assert all(v > 0 for v in parts.values()), split
    # the parts are disjoint stretches of the step: their sum is at most the step (a part
    # counted twice passes it) and, besides loop overhead, all of it (a part left out falls short)
    left = step - sum(parts.values())
    assert -1e-6 * step <= left < 0.15 * step, (left, step, split)
    # the decoder's parts: disjoint too (the remainders, attention ops and the rest, stay > 0)
    dec = prof["train_step"]["decoder_parts_ms"]
    assert set(dec) == set(study.DECODER_PARTS) | {"attention ops", "rest"}, dec
    assert all(v > 0 for v in dec.values()), dec
    demo = prof["demos"]["per_frame_ms"]
    assert {"physics", "render", "expert", "reset", "save+reload", "workers_wall"} <= set(demo)
    assert all(v > 0 for v in demo.values()), demo


# ---------------------------------------------------------------------------------------------
# The command line of study.py, and of both scripts: --help, docs/cli.md, every documented
# command
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("extra,needle", [
    (["--configs", "diagonal"], "diagonal"),
    (["--routing", "lira"], "--routing"),
    (["--seed", "1"], "--seed"),
    (["--study-seeds", "0"], "--study-seeds"),
    (["--report-only", "--threads", "1"], "--threads"),
    (["--profile", "--seeds", "1"], "--seeds"),
    (["--profile", "--eval-episodes", "3"], "--eval-episodes"),
    (["--profile-steps", "3"], "--profile-steps"),
    (["--write-cli", "x.md", "--steps", "3"], "--steps"),
    (["--seeds", "-1"], "seed"),
    (["--levels", "6"], "levels"),
])
def test_study_refuses_bad_or_ignored_flags_before_any_work(tmp_path, capsys, extra, needle):
    assert study.main(extra + ["--out", str(tmp_path / "o"), "--cache", str(tmp_path / "c")]) == 2
    one_line_error(capsys, needle)
    assert not (tmp_path / "o").exists() and not (tmp_path / "c").exists()


def test_help_gives_every_flag_a_description_and_the_default_that_applies():
    for parser, layers in ((train.build_parser(), 4), (study.build_parser(), 8),
                           (pretrain.build_parser(), 4)):
        groups = [g.title for g in parser._action_groups if g._group_actions]
        assert groups[1] in ("common", "study"), groups
        assert len(parser._actions) <= 41, len(parser._actions)  # -h and at most 40 flags
        assert len(parser.format_help().splitlines()) <= 100, parser.prog
        for a in parser._actions:
            assert a.help and "\n" not in a.help, a.option_strings
            takes_value = a.nargs != 0 and not isinstance(a, argparse.BooleanOptionalAction)
            assert "default" in a.help or not takes_value or a.dest == "help", a.option_strings
        (flag,) = [a for a in parser._actions if a.dest == "layers"]
        assert flag.help.endswith(f"(default {layers})"), flag.help
    common = [a.dest for a in train.build_parser()._action_groups[2]._group_actions]
    assert common == list(train.FLAGS[0][1]), common


def test_cli_reference_is_current():
    """docs/cli.md is what `python study.py --write-cli docs/cli.md` writes today."""
    with open(os.path.join(ROOT, "docs", "cli.md")) as f:
        assert f.read() == study.cli_markdown(), f"regenerate it: {study.WRITE_CLI}"


COMMAND = re.compile(r"python (train|study|sim|pretrain)\.py\b([^`#|&>;\n]*)")


def documented_commands():
    """(file:line, script, argv) of every python train.py / study.py / sim.py / pretrain.py in
    README.md and docs/*.md; a command stops at a backtick, #, |, &&, > or ;, and '...' and
    --help are left out (--help parses by definition, and would exit). A code block that starts
    with `git checkout COMMIT` holds an earlier commit's commands: they parse there, not here."""
    paths = [os.path.join(ROOT, "README.md")] + sorted(
        os.path.join(ROOT, "docs", n) for n in os.listdir(os.path.join(ROOT, "docs"))
        if n.endswith(".md"))
    for path in paths:
        with open(path) as f:
            lines, earlier, fenced = f.read().splitlines(), False, False
        carry = ""  # prose: an inline command wrapped over lines is read whole, at its end
        for k, line in enumerate(lines, 1):
            if line.startswith("```"):
                earlier, fenced, carry = False, not fenced, ""
            earlier = earlier or line.startswith("git checkout ")
            if not (fenced or line.startswith("```")):
                line = f"{carry} {line}" if carry else line
                cut = line.rindex("`") if line.count("`") % 2 else len(line)
                line, carry = line[:cut], line[cut:]
            for m in ([] if earlier else COMMAND.finditer(line)):
                yield (f"{os.path.relpath(path, ROOT)}:{k}", m.group(1),
                       [t for t in m.group(2).split() if t not in ("...", "--help")])


DOCUMENTED = list(documented_commands())


@pytest.mark.parametrize("where,script,argv", DOCUMENTED, ids=[w for w, _, _ in DOCUMENTED])
def test_every_documented_command_parses(where, script, argv):
    """Each command the docs give parses with its script's own parser and passes the same
    combination rules as its main: a renamed or ignored flag fails here, naming the line."""
    module = {"train": train, "study": study, "sim": sim, "pretrain": pretrain}[script]
    parser = module.build_parser()
    parser.exit = lambda status=0, message=None: pytest.fail(f"{where}: {message}")
    args = parser.parse_args(argv)
    if script != "sim":
        try:
            plumbing.refuse_ignored(args, module.mode_rules(args))
        except ValueError as e:
            pytest.fail(f"{where}: python {script}.py {' '.join(argv)}: {e}")
