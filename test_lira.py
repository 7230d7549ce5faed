"""Tests for lira.py (model), sim.py (task), train.py (the loop) and study.py (the study, the
profiler, the flag reference). Run: python -m pytest -q"""

import argparse
import csv
import inspect
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

import lira
import sim
from lira import LiraConfig, LiraPolicy, l1_chunk_loss, route_window


def window_layers(i, r, L):
    """The layers route_window picks: each 'feature' is its own layer index."""
    return route_window(torch.arange(L).view(1, L, 1, 1), i, r).flatten().tolist()

# The models here are tiny: one thread is faster for them than two, and immune to the spin-wait
# slowdown of two threads on a busy 2-core machine. Subprocess tests set their own.
torch.set_num_threads(1)


# ---------------------------------------------------------------------------------------------
# Eq. 1: the window
# ---------------------------------------------------------------------------------------------

def brute_window(i, r, L):
    return [l for l in range(L) if abs(l - i) <= r]


@pytest.mark.parametrize("L", range(1, 9))
@pytest.mark.parametrize("r", range(0, 5))
def test_window_matches_brute_force(L, r):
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


def make_cfg(**kw):
    return LiraConfig.tiny(**kw)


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


def test_decoder_receives_routed_tokens():
    """What a PFB actually gets: 3M query tokens plus the proprio token inside, 2M at the ends."""
    cfg = make_cfg()
    policy = LiraPolicy(cfg)
    seen = []
    for block in policy.decoder.blocks:
        block.bridge.kv_query.register_forward_hook(lambda m, inp, out: seen.append(inp[0].shape[1]))
    policy.predict_chunk(fake_batch(cfg, 2))
    M = cfg.queries
    assert seen == [2 * M + 1, 3 * M + 1, 3 * M + 1, 2 * M + 1], seen


# ---------------------------------------------------------------------------------------------
# route_window
# ---------------------------------------------------------------------------------------------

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


def test_r0_is_vla_adapter_mapping():
    """r = 0: PFB i is conditioned on hidden_states[i + 1] (HF convention, index 0 = embeddings)."""
    cfg = make_cfg(routing="lira", radius=0)
    policy = LiraPolicy(cfg).eval()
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


# ---------------------------------------------------------------------------------------------
# Parameter parity across topologies
# ---------------------------------------------------------------------------------------------

def test_parameter_parity_and_strict_load(tmp_path):
    shapes = {}
    for routing, radius in (("one-to-one", 1), ("lira", 1), ("lira", 2), ("global", 1),
                            ("two-layer", 1), ("four-layer", 1)):
        torch.manual_seed(0)
        p = LiraPolicy(make_cfg(routing=routing, radius=radius))
        shapes[(routing, radius)] = {k: tuple(v.shape) for k, v in p.state_dict().items()}
    ref = shapes[("one-to-one", 1)]
    for key, s in shapes.items():
        assert s == ref, key
    base = LiraPolicy(make_cfg(routing="one-to-one"))
    target = LiraPolicy(make_cfg(routing="lira"))
    target.load_state_dict(base.state_dict(), strict=True)
    assert lira.count_parameters(base) == lira.count_parameters(target)


# ---------------------------------------------------------------------------------------------
# Eq. 3 and training
# ---------------------------------------------------------------------------------------------

def test_l1_chunk_loss_by_hand():
    pred = torch.tensor([[[1.0, 2.0], [0.0, 0.0]], [[0.5, -0.5], [3.0, 1.0]]])  # (B=2, H=2, A=2)
    target = torch.zeros(2, 2, 2)
    # per step L1 norms: [3, 0], [1, 4]; mean over H then B: (1.5 + 2.5) / 2 = 2.0
    assert l1_chunk_loss(pred, target).item() == pytest.approx(2.0)
    assert torch.nn.functional.l1_loss(pred, target).item() == pytest.approx(2.0 / 2)
    with pytest.raises(ValueError, match="pred"):
        l1_chunk_loss(pred, target[:, :1])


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
        "aux_target": torch.randn(B, cfg.aux_dim, generator=g),
        "scene_target": torch.randn(B, cfg.scene_dim, generator=g),
    }


def test_gradients_reach_every_parameter():
    cfg = make_cfg()
    torch.manual_seed(0)
    policy = LiraPolicy(cfg)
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
    policy = LiraPolicy(cfg)
    loss, _ = policy(fake_batch(cfg, 4))
    loss.backward()
    assert all(b.bridge.gate.grad.abs().item() > 0 for b in policy.decoder.blocks)


def overfit(cfg, steps, seed=0):
    torch.manual_seed(seed)
    policy = LiraPolicy(cfg)
    batch = fake_batch(cfg, 4)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3, weight_decay=0.0)
    losses = []
    for _ in range(steps):
        loss, info = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(info["action_l1"])
    return losses


def test_overfit_one_batch_and_determinism():
    cfg = make_cfg(image_size=32, layers=2)  # small, so that it runs in seconds
    losses = overfit(cfg, 200)
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])
    again = overfit(cfg, 5)
    assert again == losses[:5], (again, losses[:5])


def test_action_queries_distinct_and_chunk_varies():
    cfg = make_cfg()
    torch.manual_seed(0)
    policy = LiraPolicy(cfg)
    q = policy.decoder.action_queries
    assert all(not torch.equal(q[0], q[h]) for h in range(1, cfg.chunk))
    out = policy.predict_chunk(fake_batch(cfg, 2))
    assert out.shape == (2, cfg.chunk, cfg.action_dim)
    assert (out[:, 0] - out[:, 1]).abs().max() > 0


def test_unknown_word_does_not_crash():
    ids = lira.tokenize(["Put the zorblax cube, please!", ""], 6)
    assert ids.shape == (2, 6)
    assert ids[0, 2].item() == 1  # <unk>
    assert ids[1].tolist() == [0] * 6
    cfg = make_cfg()
    batch = fake_batch(cfg, 2)
    batch["instruction"] = ["zorblax quux", ""]
    assert torch.isfinite(LiraPolicy(cfg).predict_chunk(batch)).all()


def test_save_load_round_trip(tmp_path):
    cfg = make_cfg()
    torch.manual_seed(0)
    policy = LiraPolicy(cfg).eval()
    policy.set_normalization(torch.randn(100, cfg.action_dim) * 3, torch.randn(100, cfg.proprio_dim))
    path = tmp_path / "ckpt.pt"
    policy.save(str(path))
    loaded, _ = LiraPolicy.load(str(path), cfg)
    batch = fake_batch(cfg, 3)
    assert torch.equal(policy.predict_chunk(batch), loaded.eval().predict_chunk(batch))
    for k, v in policy.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    assert not list(tmp_path.glob("*.tmp"))


def test_load_rejects_foreign_files(tmp_path):
    cfg = make_cfg()
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a lira checkpoint"):
        LiraPolicy.load(str(junk))
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(ValueError, match="not a lira checkpoint"):
        LiraPolicy.load(str(other))
    with pytest.raises(FileNotFoundError):
        LiraPolicy.load(str(tmp_path / "missing.pt"))
    good = tmp_path / "good.pt"
    LiraPolicy(cfg).save(str(good))
    with pytest.raises(ValueError, match="width"):
        LiraPolicy.load(str(good), make_cfg(width=32))


@pytest.mark.parametrize("kw,needle", [
    ({"routing": "diagonal"}, "routing"),
    ({"radius": -1}, "radius"),
    ({"patch_size": 15}, "patch_size"),
    ({"width": 62}, "divisible"),
    ({"bridge": "fused"}, "bridge"),
    ({"condition": "none"}, "condition"),
])
def test_config_validation(kw, needle):
    with pytest.raises(ValueError, match=needle):
        LiraConfig.tiny(**kw)


def test_paper_preset_shapes():
    cfg = LiraConfig.paper_sized()
    assert (cfg.width, cfg.layers, cfg.queries, cfg.chunk, cfg.action_dim, cfg.proprio_dim) == (
        896, 24, 64, 8, 7, 8)
    assert cfg.image_size == 224 and cfg.n_cameras == 2
    with torch.device("meta"):
        policy = LiraPolicy(cfg)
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
# Layer order, the last-layer topology, and E^p's share of the routed softmax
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


@pytest.mark.parametrize("bridge", ["separate", "joint"])
def test_routed_layer_order_does_not_matter(bridge, monkeypatch):
    """Eq. 1's ascending order has no effect: the routed keys carry no position."""
    cfg = make_cfg(bridge=bridge)
    torch.manual_seed(0)
    dec = open_gates(lira.ActionDecoder(cfg).eval())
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


def test_last_layer_topology():
    """Every PFB gets R^(L) (0-based layer L-1): M query tokens, the same parameters as lira."""
    cfg = make_cfg(routing="last-layer")
    L, M = cfg.layers, cfg.queries
    assert [lira.routing_table(cfg)[i][1] for i in range(L)] == [[L - 1]] * L
    assert [nq for _, _, nq, _ in lira.routing_table(cfg)] == [M] * L
    dec = lira.ActionDecoder(cfg).eval()
    seen = []
    for block in dec.blocks:
        block.bridge.ln_query.register_forward_hook(lambda m, inp, out: seen.append(inp[0]))
    task, query, proprio, valid = random_decoder_inputs(cfg)
    with torch.no_grad():
        dec(task, query, proprio, valid)
    assert [c.shape[1] for c in seen] == [M + 1] * L
    assert all(torch.equal(c[:, :M], query[:, L - 1]) for c in seen)
    shapes = {k: v.shape for k, v in LiraPolicy(cfg).state_dict().items()}
    assert shapes == {k: v.shape for k, v in LiraPolicy(make_cfg()).state_dict().items()}


def test_proprio_share_paper_size():
    """1/(W*M+1), the numbers python lira.py prints: 0.0154, 0.0052, 0.0007 at the paper size."""
    share = {r: lira.proprio_share(LiraConfig.paper_sized(routing=r)) for r in lira.TOPOLOGIES}
    assert [round(share[r][12], 4) for r in ("one-to-one", "lira", "global")] == [
        0.0154, 0.0052, 0.0007], share
    assert share["lira"][0] == share["lira"][23] == 1 / 129
    assert share["last-layer"] == [1 / 65] * 24
    assert lira.proprio_share(LiraConfig.paper_sized(condition="task")) == [1.0] * 24  # E^p alone


def test_proprio_share_is_what_uniform_attention_gives():
    """With all routed logits equal (q = 0), the separate form's routed softmax gives E^p
    exactly proprio_share: the printed number describes the module, not just a formula."""
    cfg = make_cfg()
    bridge = lira.BridgeAttention(cfg)
    with torch.no_grad():
        bridge.q.weight.zero_()
        bridge.q.bias.zero_()
    bridge.record = True
    W, M = 3, cfg.queries
    x, task, cond = torch.randn(2, cfg.chunk, cfg.decoder_width), torch.randn(2, 5, cfg.width), \
        torch.randn(2, W * M + 1, cfg.width)
    bridge(x, task, cond, torch.ones(2, 5, dtype=torch.bool))
    mass = lira.attention_mass(bridge.routed_weights, [0, 1, 2], M)
    assert mass["proprio"] == pytest.approx(lira.proprio_share(cfg)[1]), mass
    assert mass["proprio"] == pytest.approx(1 / (W * M + 1))


# ---------------------------------------------------------------------------------------------
# Bridge Attention: both forms against hand-written references, the gate, the conditions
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
    """Bridge Attention written out: explicit projections, logits and softmaxes."""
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
    if form == "joint":
        task_logits = (g * logits(k_t)).masked_fill(pad, float("-inf"))
        w = softmax(torch.cat([logits(k_s), logits(k_c), task_logits], -1))
        y = w @ torch.cat([v_s, v_c, v_t], 2)
    else:
        y = (softmax(logits(k_s)) @ v_s + softmax(logits(k_c)) @ v_c
             + g * softmax(logits(k_t).masked_fill(pad, float("-inf"))) @ v_t)
    return linear(bridge.proj, y.permute(0, 2, 1, 3).reshape(B, H, d))


def test_bridge_forms_have_the_same_parameters():
    sep, joint = LiraPolicy(make_cfg(bridge="separate")), LiraPolicy(make_cfg(bridge="joint"))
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
        got, ref = bridge(*inputs), bridge_reference(bridge, *inputs, form)
    other = bridge_reference(bridge, *inputs, "joint" if form == "separate" else "separate")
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


@pytest.mark.parametrize("bridge", ["separate", "joint"])
def test_condition_task_ignores_queries_and_query_ignores_task(bridge):
    """The conditioning-source ablation (paper Fig. 3): condition="task" reads no R, "query"
    reads no T; each still reads the other source."""
    def shift(inputs, source):  # perturb the task features T or the query features R
        task, query, proprio, valid = inputs  # (a constant shift would vanish in the LayerNorm)
        g = torch.Generator().manual_seed(1)
        if source == "T":
            return [t + torch.randn(t.shape, generator=g) for t in task], query, proprio, valid
        return task, query + torch.randn(query.shape, generator=g), proprio, valid

    for condition, unused, used in (("task", "R", "T"), ("query", "T", "R")):
        cfg = make_cfg(bridge=bridge, condition=condition)
        torch.manual_seed(0)
        dec = open_gates(lira.ActionDecoder(cfg).eval())
        inputs = random_decoder_inputs(cfg)
        with torch.no_grad():
            base = dec(*inputs)
            same, differs = dec(*shift(inputs, unused)), dec(*shift(inputs, used))
        assert torch.equal(base, same), (condition, (base - same).abs().max().item())
        assert (base - differs).abs().max() > 1e-4, condition


def test_attention_mass_by_hand():
    # (B=1, heads=1, H=2, W*M+1 = 2*2+1): keys [layer 3: 2 keys; layer 4: 2 keys; E^p]
    w = torch.tensor([[[[0.1, 0.2, 0.3, 0.1, 0.3],
                        [0.3, 0.0, 0.1, 0.4, 0.2]]]])
    mass = lira.attention_mass(w, [3, 4], M=2)
    # per-key means [0.2, 0.1, 0.2, 0.25, 0.25]: layer 3 = 0.3, layer 4 = 0.45, E^p = 0.25
    assert mass["layers"] == pytest.approx({3: 0.3, 4: 0.45}), mass
    assert mass["proprio"] == pytest.approx(0.25) and mass["total"] == pytest.approx(1.0), mass
    half = lira.attention_mass(w / 2, [3, 4], M=2)  # a branch holding half of a joint softmax
    assert half["layers"] == pytest.approx({3: 0.15, 4: 0.225}), half
    assert half["proprio"] == pytest.approx(0.125) and half["total"] == pytest.approx(0.5), half
    with pytest.raises(ValueError, match="weights"):
        lira.attention_mass(w, [3, 4, 5], M=2)


@pytest.mark.parametrize("form", ["separate", "joint"])
def test_attention_mass_of_recorded_weights(form):
    cfg = make_cfg(bridge=form)
    torch.manual_seed(0)
    bridge = lira.BridgeAttention(cfg)
    bridge.record = True
    x, task, cond, valid = bridge_inputs(cfg)  # cond: 2 layers' M queries + E^p
    with torch.no_grad():
        bridge(x, task, cond, valid)
    assert bridge.routed_weights.shape == (2, cfg.decoder_heads, cfg.chunk, 2 * cfg.queries + 1)
    mass = lira.attention_mass(bridge.routed_weights, [1, 2], cfg.queries)
    shares = list(mass["layers"].values()) + [mass["proprio"]]
    assert all(v >= 0 for v in shares), mass
    assert sum(shares) == pytest.approx(mass["total"], abs=1e-9), mass
    if form == "separate":
        assert mass["total"] == pytest.approx(1.0), mass
    else:  # the routed keys hold part of one softmax shared with X and T
        assert 0 < mass["total"] < 1, mass


# ---------------------------------------------------------------------------------------------
# gather_queries: the HF recipe (select the query positions by mask, not by h[:, -M:])
# ---------------------------------------------------------------------------------------------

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
    policy = LiraPolicy(cfg).eval()
    batch = fake_batch(cfg, 2)
    with torch.no_grad():
        _, query_feats, _, _ = policy.features(batch)
        words = lira.tokenize(batch["instruction"], cfg.max_words)
        hidden, _, _ = policy.vlm([batch["agentview"], batch["wrist"]], words)
    mask = torch.zeros(2, hidden[0].shape[1], dtype=torch.bool)
    mask[:, -cfg.queries:] = True
    assert torch.equal(lira.gather_queries(hidden, mask), query_feats)


# ---------------------------------------------------------------------------------------------
# sim.py: the contract, determinism, an honest success check and the expert
# ---------------------------------------------------------------------------------------------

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


# ----- the contract -----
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
    assert abs(p[6] - 2 * sim.FINGER_OPEN) < 1e-3 and p[7] == -1.0, p  # starts open
    obs, reward, terminated, truncated, info = env.step(np.array([0.0, 0.0, 0.0, 1.0], np.float32))
    assert isinstance(reward, float) and 0.0 <= reward <= 1.0
    assert (terminated, truncated) == (False, False) and info["is_success"] is False
    assert info["stage"] in sim.STAGES
    assert obs["proprio"][7] == 1.0 and obs["proprio"][6] < 2 * sim.FINGER_OPEN - 0.005, obs["proprio"]
    env.close()
    env = sim.PickPlaceEnv(SIM_FAST)
    obs, _ = env.reset(seed=3)
    assert set(obs) == {"instruction", "proprio"}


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


# ----- determinism -----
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
        a, b = rollout(11, options), rollout(11, options)
        for key in ("agentview", "wrist", "proprio"):
            assert np.array_equal(a[key], b[key]), (options, key)
    c = rollout(12)
    assert not np.array_equal(a["agentview"], c["agentview"])
    assert not np.array_equal(a["proprio"], c["proprio"])


def test_reset_restores_the_nominal_scene_after_a_perturbation():
    env = sim.PickPlaceEnv(SIM_SMALL)
    first, _ = env.reset(seed=4)
    for category in sim.CATEGORIES:
        env.reset(seed=4, options={"perturbation": (category, 5)})
        again, _ = env.reset(seed=4)
        for key in ("agentview", "wrist", "proprio"):
            assert np.array_equal(first[key], again[key]), (category, key)


# ----- the expert -----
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
    assert obs["proprio"][6] < 0.005 and obs["proprio"][7] == 1.0, obs["proprio"]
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


# ----- success is honest -----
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


def place_cube(env, color, xyz):
    adr = env.model.jnt_qposadr[env.model.body(f"cube_{color}").jntadr[0]]
    env.data.qpos[adr:adr + 7] = (*xyz, 1, 0, 0, 0)
    env.data.qvel[:] = 0
    sim.mujoco.mj_forward(env.model, env.data)  # positions and contacts for the new pose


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


# ----- language grounding -----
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


def test_held_out_language_is_never_used_for_training():
    train = {t.format(color=c) for t in sim.TRAIN_TEMPLATES for c in sim.COLORS}
    env = sim.PickPlaceEnv(SIM_FAST)
    for level in range(1, 6):
        for seed in range(6):
            obs, info = env.reset(seed=seed, options={"perturbation": ("language", level), "target": "blue"})
            assert obs["instruction"] not in train, obs["instruction"]
            assert set(sim.PERTURBATIONS["language"][level - 1]["template"]).isdisjoint(sim.TRAIN_TEMPLATES)
            assert info["target"] == "blue"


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


# ----- bad input -----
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


def test_out_of_range_actions_are_clipped():
    a, b = sim.PickPlaceEnv(SIM_FAST), sim.PickPlaceEnv(SIM_FAST)
    a.reset(seed=0), b.reset(seed=0)
    oa, *_ = a.step([5.0, -3.0, 0.2, 9.0])
    ob, *_ = b.step([1.0, -1.0, 0.2, 1.0])
    assert np.array_equal(oa["proprio"], ob["proprio"])


def test_step_after_the_end_raises():
    env = sim.PickPlaceEnv(sim.SimConfig(render=False, max_steps=3))
    env.reset(seed=0)
    for _ in range(3):
        *_, truncated, _ = env.step(np.zeros(4))
    assert truncated
    with pytest.raises(RuntimeError):
        env.step(np.zeros(4))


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


# ----- demos -----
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
    assert e["proprio"].shape == (T, 8) and e["actions"].shape == (T, 4) and e["executed"].shape == (T, 4)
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


def test_ctrl_c_during_collect_demos_exits_and_leaves_no_workers():
    import select
    import signal
    import time

    # Ctrl-C in a terminal sends SIGINT to the whole process group: the parent and its pool workers
    code = ("import sim; sim.collect_demos(40, 0, sim.SimConfig(image_size=32), workers=2, "
            "progress=lambda done, total: print(done, total, flush=True))")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=os.path.dirname(os.path.abspath(__file__)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        select.select([proc.stdout], [], [], 10)  # a first chunk done: the workers are mid-episode
        assert proc.poll() is None, "collect_demos ended before the interrupt"
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=20)
        assert proc.returncode != 0 and "KeyboardInterrupt" in err, (proc.returncode, err[-2000:])
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:  # orphaned workers would keep the group alive
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            raise AssertionError("a pool worker outlived the interrupted parent")
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


# ---------------------------------------------------------------------------------------------
# train.py: the loop, its artifacts, resume, eval-only, DDP, bad input
# ---------------------------------------------------------------------------------------------

SMALL = ["--image-size", "32", "--width", "32", "--heads", "2", "--mlp-hidden", "64",
         "--decoder-width", "32", "--decoder-heads", "2", "--decoder-mlp-hidden", "64",
         "--keypoints", "4", "--demos", "3", "--steps", "10", "--batch-size", "4",
         "--eval-episodes", "2", "--eval-batch", "2", "--workers", "1", "--ckpt-every", "3",
         "--warmup", "2", "--log-every", "100", "--eval-steps", "20"]


def small_args(tmp_path, out="run", *extra):
    return SMALL + ["--cache", str(tmp_path / "cache"), "--out", str(tmp_path / out), *extra]


def read_losses(path):
    with open(os.path.join(path, "loss.csv")) as f:
        return [(int(r["step"]), float(r["loss"])) for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    import train
    tmp = tmp_path_factory.mktemp("train")
    assert train.main(small_args(tmp)) == 0
    return tmp


def test_smoke_run_writes_every_artifact(trained):
    out = trained / "run"
    for name in ("checkpoint.pt", "metrics.json", "loss.csv", "loss.png", "rollout.gif"):
        assert (out / name).stat().st_size > 0, name
    m = json.loads((out / "metrics.json").read_text())
    assert m["n_episodes"] == 2 and len(m["episodes"]) == 2
    assert 0.0 <= m["success_rate"] <= 1.0 and len(m["ci95"]) == 2
    assert {"demos_s", "train_s", "eval_s"} <= set(m["phases"])
    assert {"torch", "mujoco", "numpy", "python"} <= set(m["versions"])
    assert all(e["seed"] >= 10_000_000 for e in m["episodes"])  # disjoint from training seeds
    assert [s for s, _ in read_losses(out)] == list(range(1, 11))


def test_same_seed_same_loss_curve_and_resume_after_interrupt(trained, tmp_path, monkeypatch):
    import train
    ref = read_losses(trained / "run")
    original = train.save_checkpoint

    def save_then_interrupt(*args, **kw):  # Ctrl-C right after the step-6 checkpoint
        original(*args, **kw)
        if inspect.signature(original).bind(*args, **kw).arguments["step"] == 6:
            raise KeyboardInterrupt

    monkeypatch.setattr(train, "save_checkpoint", save_then_interrupt)
    args = small_args(trained, "interrupted")
    assert train.main(args) == 130
    monkeypatch.setattr(train, "save_checkpoint", original)
    payload = torch.load(trained / "interrupted" / "checkpoint.pt", weights_only=True)
    assert payload["step"] == 6
    assert train.main(args + ["--resume"]) == 0
    got = read_losses(trained / "interrupted")
    assert got == ref, (got, ref)


def test_eval_only_reproduces_metrics(trained):
    import train
    out = trained / "reeval"
    ckpt = str(trained / "run" / "checkpoint.pt")
    assert train.main(["--eval-only", ckpt, "--eval-episodes", "2", "--eval-batch", "2",
                       "--eval-steps", "20", "--out", str(out), "--log-every", "100"]) == 0
    a = json.loads((trained / "run" / "metrics.json").read_text())
    b = json.loads((out / "metrics.json").read_text())
    assert a["episodes"] == b["episodes"]
    assert a["success_rate"] == b["success_rate"]


@pytest.mark.parametrize("extra,needle", [
    (["--routing", "diagonal"], "routing"),
    (["--radius", "-1"], "radius"),
    (["--eval-seed", "0"], "overlap"),
])
def test_bad_input_one_line_exit_2(tmp_path, capsys, extra, needle):
    import train
    assert train.main(small_args(tmp_path, "bad", *extra)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and "Traceback" not in err, err


def test_eval_only_of_a_missing_checkpoint_exit_2(tmp_path, capsys):
    import train
    assert train.main(["--eval-only", "/nonexistent/ckpt.pt", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no such checkpoint" in err, err


def test_resume_from_other_config_exit_2(trained, capsys):
    import train
    ckpt = str(trained / "run" / "checkpoint.pt")
    args = small_args(trained, "other") + ["--width", "64", "--resume", ckpt]
    assert train.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "width" in err, err


def test_ddp_two_processes_identical_weights(trained):
    out = trained / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "train.py"] + small_args(trained, "ddp") + ["--steps", "4", "--eval-episodes", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env,
                       cwd=os.path.dirname(os.path.abspath(__file__)))
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    shas = m["ddp"]["weight_sha256"]
    assert m["ddp"]["world_size"] == 2 and len(shas) == 2 and shas[0] == shas[1], shas


# ----- reliability: refuse bad input before any work, interrupts, damaged caches -----
@pytest.mark.parametrize("extra,needle", [
    (["--eval-seed", "-5"], "eval_seed"),
    (["--device", "cuda"], "device"),
    (["--device", "foo"], "device"),
    (["--ckpt-every", "0"], "ckpt_every"),
    (["--keypoints", "-1"], "keypoints"),
    (["--mlp-hidden", "-1"], "mlp_hidden"),
    (["--aux-dim", "-1"], "aux_dim"),
    (["--stem-channels", "0"], "stem_channels"),
    (["--n-cameras", "3"], "n_cameras"),
    (["--n-cameras", "1"], "n_cameras"),
    (["--threads", "-1"], "threads"),
    (["--eval-episodes", "0"], "eval_episodes"),
    (["--demo-noise", "-1"], "demo_noise"),
    (["--aux-weight", "nan"], "aux_weight"),
    (["--lr", "inf"], "lr"),
    (["--ema", "1"], "ema"),
    (["--seed", "100000000000000000000"], "seed"),
    (["--n-action-steps", "9"], "n_action_steps"),
    (["--eval-only", __file__, "--width", "64"], "--width"),
    (["--study"], "--study"),
])
def test_bad_flags_refused_before_any_demo(tmp_path, capsys, extra, needle):
    import train
    assert train.main(small_args(tmp_path, "bad", *extra)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and "Traceback" not in err, err
    assert not (tmp_path / "cache").exists(), "demos were collected before the check"


def test_bad_output_paths_refused(tmp_path, capsys):
    import train
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    for flag, path in (("--out", afile), ("--out", afile / "sub"), ("--cache", afile)):
        args = SMALL + ["--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "o"), flag, str(path)]
        assert train.main(args) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "is a file" in err, err
    assert afile.read_text() == "keep me"


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, capsys, monkeypatch):
    import train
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
    assert train.main(small_args(tmp_path)) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "step 5" in err and "step 3" in err, err
    payload = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert payload["step"] == 3
    assert all(torch.isfinite(v).all() for v in payload["state_dict"].values() if v.is_floating_point())


def test_damaged_demo_cache_is_rebuilt(tmp_path, capsys):
    import train
    assert train.main(small_args(tmp_path, "a", "--steps", "2", "--eval-episodes", "1")) == 0
    (cache,) = (tmp_path / "cache").glob("demos-*.npz")
    good = cache.read_bytes()
    cache.write_bytes(good[: len(good) // 2])  # truncated, as by a full disk or a kill
    capsys.readouterr()
    assert train.main(small_args(tmp_path, "b", "--steps", "2", "--eval-episodes", "1")) == 0
    out = capsys.readouterr().out
    assert "damaged" in out and str(cache) in out, out[-2000:]
    assert cache.read_bytes() == good  # the same demos again: they are derived data


def test_ctrl_c_during_demo_collection_exits_130(tmp_path):
    import select
    import signal
    import time as _time
    cmd = [sys.executable, "train.py", *small_args(tmp_path), "--demos", "60", "--workers", "2",
           "--log-every", "0.5"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, cwd=os.path.dirname(os.path.abspath(__file__)))
    try:
        deadline = _time.time() + 60
        while _time.time() < deadline:  # wait for the first [demos] progress line
            ready, _, _ = select.select([proc.stdout], [], [], 1.0)
            if ready and "[demos]" in proc.stdout.readline():
                break
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130, (proc.returncode, err[-2000:])
        assert "no checkpoint had been written yet" in err and "Traceback" not in err, err[-2000:]
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not list((tmp_path / "cache").glob("*.npz")), "a partial cache was left"


def test_eval_only_labels_a_privileged_checkpoint(tmp_path):
    import train
    mlp_ignores = {"--width", "--heads", "--mlp-hidden", "--decoder-width", "--decoder-heads",
                   "--decoder-mlp-hidden", "--keypoints"}
    args = [x for i, x in enumerate(SMALL) if x not in mlp_ignores and
            not (i and SMALL[i - 1] in mlp_ignores)]
    assert train.main(args + ["--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "priv"),
                              "--obs", "privileged", "--steps", "3", "--eval-episodes", "1"]) == 0
    out = tmp_path / "re"
    assert train.main(["--eval-only", str(tmp_path / "priv" / "checkpoint.pt"), "--eval-episodes",
                       "1", "--eval-batch", "1", "--eval-steps", "20", "--out", str(out),
                       "--log-every", "100"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["routing"].startswith("privileged"), m["routing"]


# ----- the recipe: a fair auxiliary signal, the weight average, the profile -----
@pytest.mark.parametrize("aux_layers", lira.AUX_READS)
def test_aux_signal_is_the_same_for_every_routing(aux_layers):
    """The auxiliary heads read only VLM features (queries or task tokens, and the keypoints):
    with the same weights and batch, every topology gets the same aux targets and loss."""
    torch.manual_seed(0)
    cfg = LiraConfig.tiny(image_size=32, width=32, heads=2, mlp_hidden=64, decoder_width=32,
                          decoder_heads=2, decoder_mlp_hidden=64, keypoints=4, layers=4,
                          aux_layers=aux_layers)
    ref = LiraPolicy(cfg)
    batch = fake_batch(cfg, 3)
    losses = {}
    for routing in lira.TOPOLOGIES:
        p = LiraPolicy(LiraConfig(**{**vars(cfg), "routing": routing}))
        p.load_state_dict(ref.state_dict(), strict=True)
        _, info = p(batch)
        losses[routing] = info["aux_l1"]
        assert p.cfg.aux_weight == cfg.aux_weight
    assert len(set(losses.values())) == 1, losses


def test_each_aux_reading_supervises_every_layer_at_the_weight_last_gives_the_last():
    """aux_layers='each': one head per layer, and the aux loss is the sum of the per-layer L1s,
    so every layer's queries get the supervision that 'last' gives R^(L)."""
    torch.manual_seed(0)
    kw = dict(image_size=32, width=32, heads=2, mlp_hidden=64, decoder_width=32, decoder_heads=2,
              decoder_mlp_hidden=64, keypoints=4, layers=3, scene_dim=0)
    each = LiraPolicy(LiraConfig.tiny(aux_layers="each", **kw))
    batch = fake_batch(each.cfg, 4)
    _, aux_input, _ = each._chunk(batch)
    assert aux_input.shape == (4, 3, 32) and each.aux_head.weight.shape == (3, 32, 12)
    est = each.aux_head(aux_input).detach()  # (B, L, aux_dim)
    for l in range(3):  # layer l's estimate uses its own head only
        own = (aux_input[:, l] @ each.aux_head.weight[l] + each.aux_head.bias[l]).detach()
        torch.testing.assert_close(est[:, l], own)
    target = (batch["aux_target"] - each.aux_mean) / each.aux_std
    per_layer = [(est[:, l] - target).abs().mean() for l in range(3)]
    _, info = each(batch)
    assert info["aux_l1"] == pytest.approx(float(sum(per_layer)), rel=1e-5)
    # "last" with layer L's head is exactly the last term of that sum
    last = LiraPolicy(LiraConfig.tiny(aux_layers="last", **kw))
    state = {k: v for k, v in each.state_dict().items() if not k.startswith("aux_head.")}
    state["aux_head.weight"] = each.aux_head.weight[-1].T.detach().clone()
    state["aux_head.bias"] = each.aux_head.bias[-1].detach().clone()
    last.load_state_dict(state, strict=True)
    assert last(batch)[1]["aux_l1"] == pytest.approx(float(per_layer[-1]), rel=1e-5)


def test_compare_gives_both_routings_the_same_aux_setup(tmp_path):
    import train
    assert train.main(small_args(tmp_path, "cmp", "--compare", "--steps", "2",
                                 "--eval-episodes", "1")) == 0
    rows = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert [r["routing"] for r in rows] == ["one-to-one", "lira"]
    for key in ("aux_dim", "scene_dim", "aux_weight", "queries", "layers"):
        assert rows[0]["config"][key] == rows[1]["config"][key], key
    assert rows[0]["demo_cache"] == rows[1]["demo_cache"]  # the same demos, so the same targets


def test_weight_average_is_what_gets_saved(tmp_path):
    import train
    assert train.main(small_args(tmp_path, "ema", "--steps", "4", "--eval-episodes", "1",
                                 "--ema", "0.99")) == 0
    payload = torch.load(tmp_path / "ema" / "checkpoint.pt", weights_only=True)
    avg, last = payload["state_dict"], payload["train_state_dict"]
    assert avg.keys() == last.keys()
    assert any(not torch.equal(avg[k], last[k]) for k in avg), "the average equals the last iterate"
    assert train.main(small_args(tmp_path, "noema", "--steps", "4", "--eval-episodes", "1",
                                 "--ema", "0")) == 0
    p0 = torch.load(tmp_path / "noema" / "checkpoint.pt", weights_only=True)
    assert all(torch.equal(p0["state_dict"][k], p0["train_state_dict"][k]) for k in avg)


def test_profile_command_reports_every_part_and_times_the_loops_step(tmp_path, monkeypatch):
    """study.py --profile times train.train_step, the function the training loop calls: every
    step it times (5 warm-up + 2) and every step of the train() run after it go through it."""
    import study
    import train
    calls, real = [], train.train_step
    monkeypatch.setattr(train, "train_step", lambda *a, **k: calls.append(1) or real(*a, **k))
    out = tmp_path / "prof"
    assert study.main(["--profile", "--smoke", "--profile-steps", "2", "--profile-demos", "1",
                       "--cache", str(tmp_path / "cache"), "--out", str(out)]) == 0
    assert len(calls) == 5 + 2 + 2, len(calls)
    prof = json.loads((out / "profile.json").read_text())
    assert {"data", "vision", "vlm", "decoder", "backward", "optimizer"} <= set(prof["train_step"]["split_ms"])
    assert {"physics", "render", "expert", "save+reload"} <= set(prof["demos"]["per_frame_ms"])
    assert all(v >= 0 for v in prof["demos"]["per_frame_ms"].values())


# ----- the routing study -----
def test_paired_bootstrap_on_known_data():
    import study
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


def test_beside_paper_tables_pool_what_ran_and_mark_the_rest():
    import study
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
    import study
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


def test_attention_probe_shares(tmp_path):
    import train
    cfg = LiraConfig.tiny(image_size=32, width=32, heads=2, mlp_hidden=64, decoder_width=32,
                          decoder_heads=2, decoder_mlp_hidden=64, keypoints=4, layers=5)
    policy = LiraPolicy(cfg)
    probe = train.AttentionProbe(policy)
    policy.predict_chunk(fake_batch(cfg, 4))
    att = probe.close()
    assert att["frames"] == 4 and len(att["pfb"]) == 5
    for i, m in enumerate(att["pfb"]):
        assert [int(l) for l in m["layers"]] == lira.routing_table(cfg)[i][1]
        assert min(m["layers"].values()) >= 0 and m["proprio"] >= 0
        assert abs(sum(m["layers"].values()) + m["proprio"] - 1) < 1e-6, m
        assert m["gate"] == 0.0
    assert not any(b.bridge.record for b in policy.decoder.blocks)


def test_study_skips_finished_runs_and_refuses_another_config(tmp_path, capsys, monkeypatch):
    import study
    import train
    args = ["--smoke", "--configs", "last-layer", "--other-seeds", "0", "--levels", "1",
            "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "study")]
    assert study.main(args) == 0
    report = json.loads((tmp_path / "study" / "study.json").read_text())
    runs = {(r["config"], r["seed"]) for r in report["runs"]}
    assert runs == {("last-layer", 0)}
    for r in report["runs"]:
        assert r["command"].startswith("python train.py --tiny") and "--layers 8" in r["command"]
        parsed = train.build_parser().parse_args(r["command"].split()[2:])  # it reproduces the run
        train.refuse_ignored(parsed, train.mode_rules(parsed))
        cfg, tcfg = train.configs_from_args(parsed)
        assert (cfg.routing, cfg.layers, tcfg.steps, tcfg.out) == (
            "last-layer", 8, 6, str(tmp_path / "study" / "last-layer-seed0")), r["command"]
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
    import shutil
    shutil.rmtree(tmp_path / "study" / "last-layer-seed0")
    assert study.main(args) == 0
    assert capsys.readouterr().out.count("done earlier, skipped") == 1
    before = (tmp_path / "study" / "study.json").read_text()
    assert study.main(args + ["--steps", "7"]) == 2  # another recipe in the same folder
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "steps" in err, err
    assert (tmp_path / "study" / "study.json").read_text() == before


def test_save_removes_temp_files_left_by_a_killed_save_only(tmp_path):
    """A dead process's leftover temp file goes; a live run's (saving into the same folder) and
    another file's stay."""
    path = tmp_path / "checkpoint.pt"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live = os.getppid()
    (tmp_path / f"checkpoint.pt.{dead.pid}.abc123.tmp").write_bytes(b"half a checkpoint")
    (tmp_path / f"checkpoint.pt.{live}.def456.tmp").write_bytes(b"a live run's save")
    (tmp_path / "other.pt.1.x.tmp").write_bytes(b"not ours")
    lira.save_atomic({"format": lira.CHECKPOINT_FORMAT, "x": torch.ones(2)}, str(path))
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "checkpoint.pt", f"checkpoint.pt.{live}.def456.tmp", "other.pt.1.x.tmp"]
    assert torch.equal(torch.load(path, weights_only=True)["x"], torch.ones(2))


def test_every_suite_instruction_fits_the_word_budget():
    """The language category measures the policy, not a truncating tokenizer."""
    cfg = LiraConfig.tiny()
    assert cfg.max_words >= sim.MAX_INSTRUCTION_WORDS
    for text in sim.all_instructions():
        words = sim.instruction_words(text)
        assert len(words) <= cfg.max_words, text
        ids = lira.tokenize([text], cfg.max_words)[0]
        assert int((ids != 0).sum()) == len(words), text  # nothing cut


def test_demo_collection_lock(tmp_path):
    """Runs side by side collect the same demos once: a live collector is waited for, a dead
    one's lock is taken over."""
    import threading
    import train
    path = str(tmp_path / "demos-x.npz")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    (tmp_path / "demos-x.npz.lock").write_text(dead)
    lock = train.claim_collection(path)
    assert lock == path + ".lock" and open(lock).read() == str(os.getpid())
    threading.Timer(0.5, lambda: open(path, "wb").close()).start()  # the "other" collector ends
    assert train.claim_collection(path) is None  # we hold the lock as that other process here
    os.remove(lock)


# ----- augmentation and the evaluation record -----
def test_random_shift_crops_a_shifted_window_of_the_padded_image():
    import train
    g = torch.Generator().manual_seed(0)
    img = torch.arange(2 * 8 * 8 * 3, dtype=torch.int64).remainder(251).to(torch.uint8)
    img = img.view(2, 8, 8, 3)  # (B, S, S, 3)
    batch = {"agentview": img, "wrist": img.clone(), "proprio": torch.zeros(2, 8)}
    out = train.random_shift(batch, 2, g)
    assert out["agentview"].shape == img.shape and out["agentview"].dtype == torch.uint8
    assert out["proprio"] is batch["proprio"]
    padded = torch.nn.functional.pad(img.permute(0, 3, 1, 2).float(), (2,) * 4, mode="replicate")
    padded = padded.permute(0, 2, 3, 1).to(torch.uint8)  # (B, 12, 12, 3)
    for b in range(2):  # every output is some 8x8 window of the padded image
        windows = [(dy, dx) for dy in range(5) for dx in range(5)
                   if torch.equal(padded[b, dy:dy + 8, dx:dx + 8], out["agentview"][b])]
        assert windows, f"sample {b} is not a crop of its padded image"
    again = train.random_shift(batch, 2, torch.Generator().manual_seed(0))
    assert torch.equal(again["agentview"], out["agentview"]), "the same generator state must give the same shifts"
    assert torch.equal(train.random_shift(batch, 0, g)["wrist"], img)


def test_evaluation_records_how_far_each_failure_got(tmp_path):
    import train
    assert train.main(small_args(tmp_path, "stages", "--steps", "2", "--eval-episodes", "2")) == 0
    m = json.loads((tmp_path / "stages" / "metrics.json").read_text())
    stages = dict(m["failures_by_stage"])
    wrong = stages.pop("hand_at_another_cube")
    assert set(stages) == set(sim.STAGES[:-1])
    assert sum(stages.values()) == m["n_episodes"] - m["n_success"] >= wrong >= 0
    assert all(e["nearest_cube_at_end"] in sim.COLORS for e in m["episodes"])
    assert all(e["best_stage"] in sim.STAGES for e in m["episodes"])
    probe = m["grounding_probe"]  # the default aux reading, "each": one estimate per layer
    assert probe["frames"] == m["n_episodes"] and len(probe["layers"]) == m["config"]["layers"]
    assert all(l["median_cm"] >= 0 and 0 <= l["wrong_cube"] <= 1 for l in probe["layers"])


class _CubeOracle:
    """Stands in for a policy in grounding_probe: puts the named cube (offset=0) or the next
    colour's cube (offset=1) of each environment's scene at every one of `reads` layers."""

    def __init__(self, envs, offset, reads=2):
        self.envs, self.offset, self.reads = envs, offset, reads

    def predict_aux(self, obs):
        rows = []
        for env, instruction in zip(self.envs, obs["instruction"]):
            colour = sim.COLORS[(sim.COLORS.index(env.target) + self.offset) % len(sim.COLORS)]
            rows.append(np.tile(env.cube_positions()[colour], (self.reads, 1)))
        est = torch.tensor(np.stack(rows), dtype=torch.float32)  # (B, reads, 3)
        return torch.cat([est, torch.zeros(len(rows), self.reads, 9)], -1)  # (B, reads, 12)


def test_grounding_probe_scores_the_named_cube_right_and_another_cube_wrong():
    import train
    envs = [sim.PickPlaceEnv(sim.SimConfig(image_size=32)) for _ in range(2)]
    seeds = [10_000_000 + k for k in range(3)]  # two waves, the second not full
    right = train.grounding_probe(_CubeOracle(envs, 0), envs, seeds, torch.device("cpu"))
    assert right["frames"] == 3 and len(right["layers"]) == 2
    assert all(l["median_cm"] < 1e-3 and l["wrong_cube"] == 0 for l in right["layers"])
    wrong = train.grounding_probe(_CubeOracle(envs, 1), envs, seeds, torch.device("cpu"))
    assert all(l["wrong_cube"] == 1 and l["median_cm"] > 2 for l in wrong["layers"])
    for env in envs:
        env.close()


def test_batches_oversample_key_frames_only_when_asked():
    """key_share = 0 draws exactly what uniform sampling draws; key_share = 0.5 draws half the
    batch from the key frames: each episode's first key_frames frames and the key_frames up to
    each change of the gripper label, never across episodes."""
    import train
    lengths = np.array([5, 12, 3, 20])
    n = int(lengths.sum())
    grip = np.concatenate([[-1] * 5, [-1] * 6 + [1] * 4 + [-1] * 2, [1] * 3, [-1] * 20])
    actions = np.zeros((n, 4), np.float32)
    actions[:, 3] = grip  # changes at frame 11 (close) and 15 (open) of episode 1 only
    demos = {"lengths": lengths, "instructions": np.array(["put the red cube on the plate"] * 4),
             "proprio": np.zeros((n, 8), np.float32), "privileged": np.zeros((n, 6), np.float32),
             "cubes": np.zeros((n, 9), np.float32), "actions": actions}
    data = train.ChunkDataset(demos, LiraConfig.tiny())
    openings = {0, 1, 2, 3, 5, 6, 7, 8, 17, 18, 19, 20, 21, 22, 23}  # episode 2 has 3 frames
    assert set(data.key_frame_index(4).tolist()) == openings | {8, 9, 10, 11, 12, 13, 14, 15}
    assert set(data.key_frame_index(1).tolist()) == {0, 5, 17, 20, 11, 15}
    uniform = train.TrainConfig(batch_size=64, key_share=0.0)
    assert np.array_equal(data.sample(uniform, torch.Generator().manual_seed(3)),
                          torch.randint(n, (64,), generator=torch.Generator().manual_seed(3)).numpy())
    tcfg = train.TrainConfig(batch_size=64, key_share=0.5, key_frames=4, key_events="both")
    idx = data.sample(tcfg, torch.Generator().manual_seed(3))
    assert idx.shape == (64,) and idx.min() >= 0 and idx.max() < n
    assert set(idx[:32].tolist()) <= set(data.key_frame_index(4).tolist())
    assert len(set(idx[:32].tolist())) > 4 and not set(idx[32:].tolist()) <= set(data.key_frame_index(4).tolist())
    assert np.array_equal(idx, data.sample(tcfg, torch.Generator().manual_seed(3)))
    start = train.TrainConfig(batch_size=64, key_share=0.5, key_frames=4, key_events="start")
    idx = data.sample(start, torch.Generator().manual_seed(3))
    offset = idx - data.starts[data.episode[idx]]  # frame number inside its episode
    assert (offset[:32] < 4).all() and len(set(data.episode[idx[:32]])) > 1
    g = torch.Generator().manual_seed(3)  # the draws of commit 3bb8cfd's --start-share 0.5
    old = torch.randint(n, (64,), generator=g).numpy()
    ep, off = torch.randint(4, (32,), generator=g).numpy(), torch.randint(4, (32,), generator=g).numpy()
    old[:32] = data.starts[ep] + np.minimum(off, lengths[ep] - 1)
    assert np.array_equal(idx, old)
    with pytest.raises(ValueError, match="key_events"):
        train.TrainConfig(key_events="grip")
    with pytest.raises(ValueError, match="key_share"):
        train.TrainConfig(key_share=1.5)
    with pytest.raises(ValueError, match="key_frames"):
        train.TrainConfig(key_frames=0)


@pytest.mark.parametrize("words_first", [False, True])
def test_word_order_decides_whether_camera_tokens_see_the_instruction(words_first):
    """Causal attention: camera tokens see the words only when the words come first; the
    queries (last) see them either way; an empty instruction gives finite features."""
    torch.manual_seed(0)
    cfg = LiraConfig.tiny(image_size=32, width=32, heads=2, mlp_hidden=64, keypoints=4,
                          film=False, words_first=words_first)
    vlm = lira.TinyVLM(cfg).eval()
    img = torch.randint(0, 255, (1, 32, 32, 3), dtype=torch.uint8)
    a = lira.tokenize(["put the red cube on the plate"], cfg.max_words)
    b = lira.tokenize(["put the blue cube on the plate"], cfg.max_words)
    with torch.no_grad():
        (ha, va, _), (hb, _, _) = vlm([img, img], a), vlm([img, img], b)
        h0, _, _ = vlm([img, img], lira.tokenize([""], cfg.max_words))
    n_cam = cfg.n_cameras * (cfg.grid ** 2 + cfg.keypoints)
    cams = slice(cfg.max_words, cfg.n_task) if words_first else slice(0, n_cam)
    moved = (ha[-1][:, cams] - hb[-1][:, cams]).abs().max().item()
    assert (moved > 1e-4) == words_first, moved
    assert (ha[-1][:, -cfg.queries:] - hb[-1][:, -cfg.queries:]).abs().max() > 1e-4
    assert va.shape == (1, cfg.n_task) and int(va.sum()) == n_cam + 7
    assert all(torch.isfinite(h).all() for h in h0)


def test_study_side_by_side_skips_a_run_another_process_holds(tmp_path, capsys, monkeypatch):
    """Two studies in one folder: a run whose lock a live process holds is skipped, not run
    twice; a lock left by a dead process is taken over; no lock is left behind."""
    import study
    args = ["--smoke", "--configs", "last-layer", "--other-seeds", "0", "1", "--levels", "1",
            "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "study")]
    held, stale = tmp_path / "study" / "last-layer-seed0", tmp_path / "study" / "last-layer-seed1"
    held.mkdir(parents=True), stale.mkdir(parents=True)
    (held / "study-run.lock").write_text(str(os.getppid()))  # alive, and not us
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    (stale / "study-run.lock").write_text(dead)
    ran = []
    real = study.study_run
    monkeypatch.setattr(study, "study_run", lambda name, c, t, *a: ran.append(t.seed) or real(name, c, t, *a))
    assert study.main(args) == 0
    assert ran == [1], ran
    assert "is running it; skipped" in capsys.readouterr().out
    assert not (stale / "study-run.lock").exists() and (held / "study-run.lock").exists()
    report = json.loads((tmp_path / "study" / "study.json").read_text())
    assert {(r["config"], r["seed"]) for r in report["runs"]} == {("last-layer", 1)}


def test_the_committed_study_report_still_matches_its_settings():
    """docs/study.json was made before key_share existed: its manifest must still match the
    settings its README command gives (uniform sampling), or the study could not be resumed."""
    import dataclasses
    import study
    import train
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "docs", "study.json")
    if not os.path.exists(path):
        pytest.skip("no committed study report")
    report = json.load(open(path))
    command = report["runs"][0]["command"].split()
    args = train.build_parser().parse_args(command[2:])
    train.refuse_ignored(args, train.mode_rules(args))
    cfg, tcfg = train.configs_from_args(args)
    m = study.study_manifest(cfg, dataclasses.replace(tcfg, out="x", seed=0), args.levels)
    assert m == report["manifest"]


# ----- the restructure changed nothing that learns; the command line tells the truth -----
def test_first_losses_and_demos_are_those_of_the_code_before_the_restructure(trained):
    """Computed with commit 9736552's train.py (SMALL, seed 0, one torch thread): a change in
    the demos, the sampler, the model, the optimiser or the schedule moves these numbers."""
    before = [7.242796897888184, 6.588708877563477, 10.071819305419922, 6.790715217590332,
              8.1243257522583]
    got = [loss for _, loss in read_losses(trained / "run")[:5]]
    assert got == pytest.approx(before, rel=1e-5), (got, before)
    m = json.loads((trained / "run" / "metrics.json").read_text())
    with np.load(m["demo_cache"]) as d:
        assert d["lengths"].tolist() == [44, 40, 50] and d["seeds"].tolist() == [0, 1, 2]


def test_another_seed_gives_other_demos_and_another_loss_curve(trained):
    import train
    assert train.main(small_args(trained, "seed1", "--seed", "1", "--steps", "3",
                                 "--eval-episodes", "1")) == 0
    a, b = (json.loads((trained / r / "metrics.json").read_text()) for r in ("run", "seed1"))
    assert a["demo_cache"] != b["demo_cache"]
    with np.load(a["demo_cache"]) as da, np.load(b["demo_cache"]) as db:
        assert db["seeds"].tolist() == [100_000, 100_001, 100_002]
        assert da["actions"].shape != db["actions"].shape or not np.array_equal(da["actions"], db["actions"])
    got = [loss for _, loss in read_losses(trained / "seed1")]
    assert got == pytest.approx([6.75535774230957, 8.809020042419434, 8.758990287780762], rel=1e-5), got
    assert got != [loss for _, loss in read_losses(trained / "run")[:3]]


def test_report_only_rewrites_the_committed_report(tmp_path):
    """study.py --report-only on a copy of docs/study.json writes the committed docs/study.md."""
    import shutil
    import study
    root = os.path.dirname(os.path.abspath(__file__))
    if not os.path.exists(os.path.join(root, "docs", "study.json")):
        pytest.skip("no committed study report")
    (tmp_path / "rep").mkdir()
    shutil.copy(os.path.join(root, "docs", "study.json"), tmp_path / "rep")
    assert study.main(["--demos", "1000", "--steps", "6000", "--key-share", "0", "--aux-layers",
                       "last", "--out", str(tmp_path / "runs"), "--report", str(tmp_path / "rep"),
                       "--report-only"]) == 0
    with open(os.path.join(root, "docs", "study.md")) as f:
        assert (tmp_path / "rep" / "study.md").read_text() == f.read()


TRAIN_REFUSED = [  # (flags, a flag the refusal names): each combination would ignore that flag
    (["--eval-only", __file__, "--compare"], "--compare"),
    (["--eval-only", __file__, "--resume"], "--resume"),
    (["--eval-only", __file__, "--steps", "5"], "--steps"),
    (["--eval-only", __file__, "--demos", "5"], "--demos"),
    (["--eval-only", __file__, "--lr", "0.1"], "--lr"),
    (["--eval-only", __file__, "--seed", "1"], "--seed"),
    (["--eval-only", __file__, "--layers", "8"], "--layers"),
    (["--eval-only", __file__, "--obs", "privileged"], "--obs"),
    (["--levels", "1"], "--levels"),
    (["--suite-episodes", "3"], "--suite-episodes"),
    (["--compare", "--routing", "global"], "--routing"),
    (["--compare", "--resume", "x.pt"], "--resume"),
    (["--routing", "global", "--radius", "2"], "--radius"),
    (["--obs", "privileged", "--width", "32"], "--width"),
    (["--obs", "privileged", "--compare"], "--compare"),
    (["--key-share", "0", "--key-frames", "2"], "--key-frames"),
]
TRAIN_READ = [  # combinations whose every flag is read
    ["--eval-only", "x.pt", "--tiny", "--perturb", "all", "--levels", "1", "--eval-episodes", "3",
     "--suite-episodes", "2", "--target", "red", "--threads", "1", "--device", "cpu"],
    ["--compare", "--resume", "--radius", "2", "--steps", "5"],
    ["--routing", "lira", "--radius", "2"],
    ["--obs", "privileged", "--image-size", "32", "--chunk", "8"],
    ["--key-share", "0.5", "--key-frames", "2", "--key-events", "both"],
]


@pytest.mark.parametrize("extra,needle", TRAIN_REFUSED)
def test_train_refuses_a_flag_its_mode_would_ignore(tmp_path, capsys, extra, needle):
    import train
    assert train.main(extra + ["--out", str(tmp_path / "o"), "--cache", str(tmp_path / "c")]
                      if "--eval-only" not in extra else extra + ["--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and "would be ignored" in err, err
    assert not (tmp_path / "o").exists() and not (tmp_path / "c").exists()


@pytest.mark.parametrize("argv", TRAIN_READ)
def test_train_accepts_combinations_whose_every_flag_is_read(argv):
    import train
    args = train.build_parser().parse_args(argv)
    train.refuse_ignored(args, train.mode_rules(args))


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
    (["--obs", "privileged"], "--obs"),
    (["--seeds", "-1"], "seed"),
    (["--levels", "6"], "levels"),
])
def test_study_refuses_bad_or_ignored_flags_before_any_work(tmp_path, capsys, extra, needle):
    import study
    assert study.main(extra + ["--out", str(tmp_path / "o"), "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and "Traceback" not in err, err
    assert not (tmp_path / "o").exists() and not (tmp_path / "c").exists()


def test_help_gives_every_flag_a_description_and_the_default_that_applies():
    import study
    import train
    for parser, layers in ((train.build_parser(), 4), (study.build_parser(), 8)):
        groups = [g.title for g in parser._action_groups if g._group_actions]
        assert groups[1] in ("common flags", "study"), groups
        for a in parser._actions:
            assert a.help and "\n" not in a.help, a.option_strings
            takes_value = a.nargs != 0 and not isinstance(a, argparse.BooleanOptionalAction)
            assert "default" in a.help or not takes_value or a.dest == "help", a.option_strings
        (flag,) = [a for a in parser._actions if a.dest == "layers"]
        assert flag.help.endswith(f"(default {layers})"), flag.help
    common = [a.dest for a in train.build_parser()._action_groups[2]._group_actions]
    assert common == list(train.COMMON), common


def test_cli_reference_is_current():
    """docs/cli.md is what `python study.py --write-cli docs/cli.md` writes today."""
    import study
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "docs", "cli.md")
    with open(path) as f:
        assert f.read() == study.cli_markdown(), f"regenerate it: {study.WRITE_CLI}"


COMMAND = re.compile(r"python (train|study|sim)\.py\b([^`#|&>;\n]*)")


def documented_commands():
    """(file:line, script, argv) of every python train.py / study.py / sim.py in README.md and
    docs/*.md; a command stops at a backtick, #, |, &&, > or ;, and '...' and --help are left
    out (--help parses by definition, and would exit)."""
    root = os.path.dirname(os.path.abspath(__file__))
    paths = [os.path.join(root, "README.md")] + sorted(
        os.path.join(root, "docs", n) for n in os.listdir(os.path.join(root, "docs"))
        if n.endswith(".md"))
    for path in paths:
        with open(path) as f:
            for k, line in enumerate(f, 1):
                for m in COMMAND.finditer(line):
                    yield (f"{os.path.relpath(path, root)}:{k}", m.group(1),
                           [t for t in m.group(2).split() if t not in ("...", "--help")])


DOCUMENTED = list(documented_commands())


@pytest.mark.parametrize("where,script,argv", DOCUMENTED, ids=[w for w, _, _ in DOCUMENTED])
def test_every_documented_command_parses(where, script, argv):
    """Each command the docs give parses with its script's own parser and passes the same
    combination rules as its main: a renamed or ignored flag fails here, naming the line."""
    import study
    import train
    module = {"train": train, "study": study, "sim": sim}[script]
    parser = module.build_parser()
    parser.exit = lambda status=0, message=None: pytest.fail(f"{where}: {message}")
    args = parser.parse_args(argv)
    if script != "sim":
        try:
            train.refuse_ignored(args, module.mode_rules(args))
        except ValueError as e:
            pytest.fail(f"{where}: python {script}.py {' '.join(argv)}: {e}")
