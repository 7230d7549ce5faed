"""study.py: the routing study (configurations x seeds, each under the perturbation suite), its
statistics, report, figures; the suite, the attention probe, the profiler; docs/cli.md.

    python study.py --report runs/study     # the whole study, on today's recipe
    python study.py --configs lira one-to-one --seeds 0 1 --other-seeds 0   # a part of it
    python study.py --suite runs/tiny/checkpoint.pt --levels 1 3 5   # one policy under the suite
    python study.py --paired runs/one-to-one --against runs/lira     # paired by seed and episode
    python study.py --profile       # the time of demos, a training step, the decoder's forward
    python study.py --write-cli docs/cli.md     # every flag of train.py, pretrain.py, study.py

Each run is train.run_one, in OUT/NAME-seedK, its nominal evaluation joined by the attention
probe and the suite (RunOptions.diagnose), recorded with the commands that reproduce it;
finished runs (there, or in the report's study.json) are skipped on restart, a cut-off run
continues from its checkpoint (only its evaluation, if every step was trained), and two studies
may run side by side into one folder and one report. The report (study.json, study.md,
study.png, one attention heatmap per configuration) pools each configuration over seeds (Wilson
95%) and compares it with one-to-one by a paired bootstrap over training seeds and episodes.
--profile times demo collection and train.train_step, the step the training loop runs, split
per part, and one-to-one's and LIRA's decoder forwards. The runs' flags are train.py's (the
study's presets: L = 8, 20 episodes per suite cell); study.py imports train.py, never the
reverse.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
import torch
import torch.nn as nn

import lira
import plumbing
import sim
import train
from lira import LiraConfig, LiraPolicy
from plumbing import log, versions, write_json
from train import RunOptions, TrainConfig


# ---------------------------------------------------------------------------------------------
# What each run is evaluated on besides its nominal episodes: where each PFB's routed attention
# goes, and the perturbation suite (RunOptions.diagnose)
# ---------------------------------------------------------------------------------------------

def attention_mass(weights: torch.Tensor, layers, M: int) -> dict:
    """Where a PFB's routed-branch attention goes. weights (B, heads, H, W*M+1) over its keys
    [R~; E^p]: the M queries of each of the W = len(layers) layers in that order, E^p last.
    Returns {"layers": {l: share}, "proprio": share, "total": share}, means over batch, heads
    and Action Queries of the weight summed over each layer's M keys."""
    W = len(layers)
    if weights.dim() != 4 or weights.shape[-1] != W * M + 1:
        raise ValueError(f"weights: expected (B, heads, H, {W}*{M}+1), got {tuple(weights.shape)}")
    per_key = weights.double().mean(dim=(0, 1, 2))  # (W*M+1,)
    per_layer = per_key[:-1].view(W, M).sum(1)  # (W,)
    return {"layers": {int(l): float(v) for l, v in zip(layers, per_layer)},
            "proprio": float(per_key[-1]), "total": float(per_key.sum())}


def routed_weights(bridge: lira.BridgeAttention, x, task, cond, task_valid) -> torch.Tensor:
    """The attention of Bridge Attention's Action Queries over [R~; E^p], recomputed from its
    inputs: (B, heads, H, W*M+1). In the joint form, the slice of the one softmax over
    [X; R~; E^p; T] that falls on [R~; E^p]."""
    q, ((k_s, _), (k_c, _), (k_t, _)) = bridge.keys(x, task, cond)
    scale = 1 / math.sqrt(q.shape[-1])
    if bridge.form == "separate":
        return (q @ k_c.transpose(-2, -1) * scale).softmax(-1)  # (B, heads, H, W*M+1)
    k = torch.cat([k_s, k_c, torch.tanh(bridge.gate) * k_t], 2)  # (B, heads, S, hs)
    logits = q @ k.transpose(-2, -1) * scale  # (B, heads, H, S)
    H, n_c = k_s.shape[2], k_c.shape[2]
    logits[..., H + n_c:] = logits[..., H + n_c:].masked_fill(~task_valid[:, None, None], -math.inf)
    return logits.softmax(-1)[..., H:H + n_c]  # (B, heads, H, W*M+1)


class AttentionProbe:
    """The attention-mass diagnostic: while open, a forward hook on every Bridge Attention adds
    its routed-branch weights (summed over batch, heads and Action Queries) to a running total;
    close() returns, per PFB i, attention_mass of the mean: the share of the branch that
    falls on each source layer and on E^p, with tanh(g), over `frames` observations."""

    def __init__(self, policy: LiraPolicy):
        self.policy, self.sums, self.frames, self.handles = policy, {}, 0, []
        for i, block in enumerate(policy.decoder.blocks):
            self.handles.append(block.bridge.register_forward_hook(self._hook(i)))

    def _hook(self, i):
        def hook(module, inputs, output):
            w = routed_weights(module, *inputs)  # (B, heads, H, W*M+1)
            self.sums[i] = self.sums.get(i, 0) + w.double().sum(dim=(0, 1, 2))  # (W*M+1,)
            if i == 0:
                self.frames += w.shape[0]
            self.heads_queries = w.shape[1] * w.shape[2]
        return hook

    def close(self) -> dict:
        cfg = self.policy.cfg
        for h in self.handles:
            h.remove()
        pfbs = []
        for i, block in enumerate(self.policy.decoder.blocks):
            layers = lira.routing_table(cfg)[i][1]
            mean = self.sums[i] / (self.frames * self.heads_queries)  # (W*M+1,)
            mass = attention_mass(mean.view(1, 1, 1, -1), layers, cfg.queries)
            mass["gate"] = float(torch.tanh(block.bridge.gate).item())
            pfbs.append(mass)
        return {"frames": self.frames, "pfb": pfbs}


def format_attention(att: dict) -> str:
    lines = [f"[attention] routed-branch share per source layer, E^p and tanh(g), "
             f"over {att['frames']} held-out frames"]
    for i, m in enumerate(att["pfb"]):
        layers = " ".join(f"{l}:{v:.2f}" for l, v in m["layers"].items())
        lines.append(f"  PFB {i:>2}  {layers:<40} E^p {m['proprio']:.3f}  tanh(g) {m['gate']:+.3f}")
    return "\n".join(lines)


def grounding_options(seed, env):
    """The language-grounding control: same scene, the instruction names another cube."""
    _, info = env.reset(seed=int(seed))
    return {"target": sim.COLORS[(sim.COLORS.index(info["target"]) + 1) % len(sim.COLORS)]}


def evaluate_perturbations(policy, envs, seeds, tcfg, device, categories, levels) -> dict:
    """{category: {level: evaluate's result}}; the grounding control has one level, "-"."""
    table = {}
    for cat in categories:
        for level in ["-"] if cat == "grounding" else levels:
            options = grounding_options if cat == "grounding" else (
                lambda s, e, c=cat, lv=level: {"perturbation": (c, lv)})
            r = train.evaluate(policy, envs, seeds, tcfg, device, options,
                               phase=cat if level == "-" else f"{cat} L{level}")
            table.setdefault(cat, {})[str(level)] = {k: v for k, v in r.items() if k != "clips"}
    return table


def format_perturbations(table: dict, levels) -> str:
    lines = [f"{'category':<12}" + "".join(f"{'L' + str(l):>16}" for l in levels)]
    for cat, row in table.items():
        cells = [f"{100 * r['success_rate']:5.1f} [{100 * r['ci95'][0]:3.0f},"
                 f"{100 * r['ci95'][1]:3.0f}]" for r in row.values()]
        lines.append(f"{cat:<12}" + "".join(f"{c:>16}" for c in cells))
    return "\n".join(lines)


def diagnostics(levels, suite_episodes: int):
    """RunOptions.diagnose of every study run and of --suite: the AttentionProbe, open during the
    nominal episodes, then the suite (every sim.CATEGORIES category at levels, and the
    grounding control) on the first suite_episodes of their seeds (0 = all of them)."""
    def diagnose(policy: LiraPolicy, tcfg: TrainConfig, device):
        probe = AttentionProbe(policy)

        def finish(envs, seeds):
            att = probe.close()
            log(format_attention(att))
            t0 = time.perf_counter()
            table = evaluate_perturbations(policy, envs, seeds[:suite_episodes or len(seeds)],
                                           tcfg, device, [*sim.CATEGORIES, "grounding"], levels)
            log("\n" + format_perturbations(table, levels))
            return {"attention": att, "perturbation": table, "perturb_s": time.perf_counter() - t0}
        return finish
    return diagnose


# ---------------------------------------------------------------------------------------------
# What a trained policy's LIRA Queries carry, layer by layer (--inspect)
# ---------------------------------------------------------------------------------------------

def start_queries(policy: LiraPolicy, tcfg: TrainConfig) -> torch.Tensor:
    """The LIRA Query tokens (M, D) a run started from: the pretrained VLM's, or, with
    --lira-queries fresh, those make_policy drew for its seed."""
    if tcfg.vlm == "cached" and tcfg.lira_queries != "fresh":
        return train.vlm_payload(tcfg, policy.cfg)["state_dict"]["query.tokens"].float()
    torch.manual_seed(tcfg.seed)
    return LiraPolicy(policy.cfg).vlm.query.tokens.detach()


def cosine_rows(a: torch.Tensor, b: torch.Tensor) -> float:
    """Mean cosine similarity of the rows of a and b (n, D), each centred on its own mean row."""
    a, b = a - a.mean(0), b - b.mean(0)
    return float(torch.nn.functional.cosine_similarity(a, b, dim=1).mean())


@torch.no_grad()
def inspect_queries(policy: LiraPolicy, tcfg: TrainConfig, device, n: int = 200) -> dict:
    """On the first frames of n probe scenes (sim.VQA_PROBE's, no demo or evaluation uses them),
    per VLM layer l, of the pooled R^(l) (mean over the M queries): "adjacent", the mean cosine
    of layers l and l+1; "kept", the cosine of R^(l) with the run's start queries and with its
    trained ones (1: unmoved); "probe", pretrain.ridge_probe's named-cube error; and "attention",
    AttentionProbe's routed-branch shares on these frames; "tokens_moved", ||Q - Q0|| / ||Q0||."""
    import pretrain
    obs, xy, cubes, named = pretrain.probe_scenes(train.sim_config(policy.cfg, tcfg), n)
    policy.eval().to(device)
    batch = lira.observation_batch(obs, device)
    probe = AttentionProbe(policy)
    trained = policy.features(batch)[1].mean(2).cpu()  # (n, L, D), while the probe is open
    policy.predict_chunk(batch)
    attention = probe.close()
    q0, q = start_queries(policy, tcfg).to(device), policy.vlm.query.tokens.data.clone()
    policy.vlm.query.tokens.data.copy_(q0)
    start = policy.features(batch)[1].mean(2).cpu()  # (n, L, D)
    policy.vlm.query.tokens.data.copy_(q)
    L = trained.shape[1]
    ridge = pretrain.ridge_probe(trained, xy, cubes, named, 3 * n // 4)
    out = {"scenes": n, "tokens_moved": float((q - q0).norm() / q0.norm()),
           "adjacent": [cosine_rows(trained[:, l], trained[:, l + 1]) for l in range(L - 1)],
           "kept": [cosine_rows(trained[:, l], start[:, l]) for l in range(L)],
           "probe_cm": [p["median_cm"] for p in ridge["layers"]], "attention": attention}
    if tcfg.task == "two-step":  # the second cube, on the frame where step 1 has just been done
        obs, xy, cubes, named = pretrain.probe_scenes(train.sim_config(policy.cfg, tcfg), n, 1)
        feats = policy.features(lira.observation_batch(obs, device))[1].mean(2).cpu()
        second = pretrain.ridge_probe(feats, xy, cubes, named, 3 * len(xy) // 4)["layers"]
        out.update(probe_second_cm=[p["median_cm"] for p in second],
                   probe_second_wrong=[p["wrong_cube"] for p in second])
    return out


def format_inspect(name: str, r: dict) -> str:
    row = lambda xs: " ".join(f"{x:.2f}" for x in xs)
    return (f"[inspect] {name}: query tokens moved {r['tokens_moved']:.2f} of their norm; over "
            f"{r['scenes']} probe scenes, pooled R^(l) cosine of layers l, l+1: "
            f"{row(r['adjacent'])}; with the start queries: {row(r['kept'])}; named cube from "
            f"R^(l) (ridge, cm): {row(r['probe_cm'])}" + (
                f"; the second cube, step 1 just done: {row(r['probe_second_cm'])} cm, "
                f"{row(r['probe_second_wrong'])} nearer another" if "probe_second_cm" in r else "")
            + "\n" + format_attention(r["attention"]))


def query_drift(cfg: LiraConfig, tcfg: TrainConfig, marks: list) -> int:
    """--drift STEP...: the run's first steps (its demos, policy, cache and batches, as train.py
    makes them), inspect_queries at each step of marks: how far the LIRA Queries and what
    R^(l) says move while the decoder is young. OUT/drift.json."""
    device = plumbing.pick_device(tcfg.device)
    demos = train.load_or_collect_demos(train.sim_config(cfg), tcfg)
    policy = train.make_policy(cfg, tcfg, demos).to(device)
    data = train.ChunkDataset(demos, cfg)
    if tcfg.vlm == "cached":  # as train.run_one
        data.cache_features(policy, device, queries=tcfg.lira_queries == "frozen")
    opt, sampler = train.make_optimizer(policy, tcfg, device), torch.Generator().manual_seed(
        tcfg.seed * 1000)  # train.train's sampler: the same batches
    rows = []
    for step in range(max(marks) + 1):
        if step in marks:
            r = inspect_queries(policy, tcfg, device)
            rows.append({"step": step, **{k: v for k, v in r.items() if k != "attention"}})
            log(f"[drift] step {step}: " + format_inspect(tcfg.lira_queries, r).split("\n")[0]
                .split(": ", 1)[1])
            policy.train()
        if step < max(marks):
            train.train_step(policy, opt, train.next_batch(data, tcfg, sampler, device),
                             train.lr_at(step, tcfg), tcfg)
    os.makedirs(tcfg.out, exist_ok=True)
    write_json({"drift": rows, "config": asdict(cfg), "train_config": asdict(tcfg),
                "versions": versions()}, os.path.join(tcfg.out, "drift.json"))
    return 0


def inspect_checkpoints(paths: list, device) -> int:
    """--inspect CKPT...: inspect_queries of each, printed and written to inspect.json beside it."""
    for path in paths:
        policy, payload = lira.load_checkpoint(path)
        tcfg = TrainConfig(**{**asdict(TrainConfig.tiny()), **payload.get("train_config", {})})
        r = inspect_queries(policy, tcfg, device)
        log(format_inspect(path, r))
        write_json(r, os.path.join(os.path.dirname(os.path.abspath(path)), "inspect.json"))
    return 0


# ---------------------------------------------------------------------------------------------
# The routing study: configurations x seeds, resumable
# ---------------------------------------------------------------------------------------------

@dataclass
class StudyOptions:
    """Which runs a study holds and where its report goes (the study flags, parsed in main)."""
    configs: tuple = ()  # configuration names (study_configs); () = all
    seeds: tuple = (0, 1, 2, 3, 4)  # training seeds of the core pair (one-to-one, lira)
    other_seeds: tuple = (0, 1, 2)  # training seeds of the other configurations
    report: str = ""  # directory of study.json, study.md and the figures ("" = --out)
    report_only: bool = False  # rewrite the report from the finished runs; run nothing
    levels: tuple = (1, 2, 3, 4, 5)  # perturbation levels of every run
    suite_episodes: int = 20  # episodes per suite cell (0 = every evaluation episode)

    def __post_init__(self):
        self.levels = tuple(self.levels)
        if not self.levels or any(not 1 <= lv <= 5 for lv in self.levels):
            raise ValueError(f"--levels {' '.join(map(str, self.levels))}: expected levels "
                             f"between 1 and 5")
        if isinstance(self.suite_episodes, bool) or not isinstance(self.suite_episodes, int) \
                or self.suite_episodes < 0:
            raise ValueError(f"--suite-episodes {self.suite_episodes}: expected an integer >= 0")


def study_configs(M: int) -> dict:
    """name -> LiraConfig overrides. Every one keeps queries = M, except the budget control."""
    return {
        "one-to-one": {"routing": "one-to-one"},
        "two-layer": {"routing": "two-layer"},
        "lira": {"routing": "lira", "radius": 1},
        "four-layer": {"routing": "four-layer"},
        "global": {"routing": "global"},
        "last-layer": {"routing": "last-layer"},
        # the paper's query-budget control: as many query keys as an interior LIRA block (3M)
        "last-layer-3M": {"routing": "last-layer", "queries": 3 * M},
    }


CORE = ("one-to-one", "lira")  # the configurations that get every --seeds seed


def study_plan(names, seeds, other_seeds) -> list:
    """[(name, seed)] in the order they run: the core pair on the first three seeds, then every
    other configuration seed by seed, then the core pair's remaining seeds. A cut-off study has
    the most useful comparisons first."""
    first = [s for s in seeds if s in other_seeds] or list(seeds[:3])
    plan = [(n, s) for s in first for n in names if n in CORE]
    plan += [(n, s) for s in other_seeds for n in names if n not in CORE]
    plan += [(n, s) for s in seeds for n in names if n in CORE and (n, s) not in plan]
    return plan


def command_flags(cfg: LiraConfig, tcfg: TrainConfig, groups=None) -> list:
    """The flags that turn the tiny presets, with tcfg.task's defaults, into (cfg, tcfg), as
    train.build_parser reads them (with groups, a parser of those flag groups): a run's command
    in the study's records."""
    own, out = {n for _, names in groups or train.FLAGS for n in names}, []
    implied = train.TASK_DEFAULTS.get(tcfg.task, {})  # what --task alone already sets
    for obj, base in ((cfg, LiraConfig.tiny()), (tcfg, TrainConfig.tiny())):
        base = replace(base, **{k: v for k, v in implied.items() if hasattr(base, k)})
        for f in fields(obj):
            v, b = getattr(obj, f.name), getattr(base, f.name)
            flag = "--" + f.name.replace("_", "-")
            if v == b:
                continue
            if f.name not in own:
                out += ["--set", f"{f.name}={plumbing.show(v).replace(' ', ',')}"]
            elif isinstance(b, bool):
                out.append(flag if v else "--no-" + f.name.replace("_", "-"))
            else:
                out += [flag, str(v)]
    return out


def run_command(cfg, tcfg, opts: StudyOptions) -> str:
    """What reproduces a run: train.py trains it and evaluates it nominally, then study.py
    --suite evaluates its checkpoint again, with the attention probe and the suite."""
    evaluation = {f.name: getattr(tcfg, f.name) for f in fields(TrainConfig)
                  if f.metadata["group"] == "evaluation"}
    suite = command_flags(LiraConfig.tiny(), replace(TrainConfig.tiny(), **evaluation), GROUPS)
    return " ".join(["python train.py --tiny", *command_flags(cfg, tcfg), "&& python study.py "
                     "--suite", os.path.join(tcfg.out, "checkpoint.pt"), *suite, "--levels",
                     *map(str, opts.levels), "--suite-episodes", str(opts.suite_episodes)])


def study_record(name: str, cfg: LiraConfig, tcfg: TrainConfig, opts: StudyOptions,
                 metrics: dict) -> dict:
    """One run of docs/study.json: settings, the exact command, successes, attention, gates."""
    def counts(r):
        return {"successes": int(r["n_success"]), "episodes": int(r["n_episodes"])}

    def outcomes(r):  # per episode, in evaluation-seed order: pairs runs by episode seed
        return "".join("1" if e["success"] else "0" for e in r["episodes"])
    pert = metrics["perturbation"]
    att = metrics.get("attention", {"frames": 0, "pfb": []})
    return {
        "config": name, "routing": cfg.routing, "radius": cfg.radius, "queries": cfg.queries,
        "layers": cfg.layers, "seed": tcfg.seed, "command": run_command(cfg, tcfg, opts),
        "nominal": counts(metrics), "nominal_outcomes": outcomes(metrics),
        **({"nominal_steps": "".join(str(e["steps_done"]) for e in metrics["episodes"])}
           if tcfg.task == "two-step" else {}),  # per episode the steps completed: 0, 1, 2
        "perturbed": {c: {lv: counts(r) for lv, r in row.items()} for c, row in pert.items()
                      if c != "grounding"},
        "perturbed_outcomes": {c: {lv: outcomes(r) for lv, r in row.items()}
                               for c, row in pert.items() if c != "grounding"},
        "grounding": counts(pert["grounding"]["-"]) if "grounding" in pert else None,
        "attention_frames": att["frames"],
        "attention_mass": [{"layers": m["layers"], "proprio": m["proprio"]} for m in att["pfb"]],
        "gate": [m["gate"] for m in att["pfb"]],
        "eval_seed": tcfg.eval_seed, "train_s": metrics["phases"].get("train_s"),
    }


def study_manifest(cfg: LiraConfig, tcfg: TrainConfig, opts: StudyOptions) -> dict:
    """What every run of a study shares; a study folder made with other settings is refused."""
    shared = {k: v for k, v in asdict(tcfg).items()
              if k not in ("out", "seed", "workers", "threads", "device", "log_every", "cache")}
    shared["suite_episodes"] = opts.suite_episodes
    if tcfg.vlm == "scratch":  # no pretrained VLM is read: recorded as before --vlm existed
        del shared["vlm"], shared["vlm_checkpoint"]
    model = {k: v for k, v in asdict(cfg).items() if k not in ("routing", "radius", "queries")}
    return json.loads(json.dumps({"model": model, "train": shared, "levels": list(opts.levels)}))


def manifest_diff(old: dict, new: dict) -> str:
    """The settings two study manifests disagree on, comma-separated."""
    diff = sorted(k for part in ("model", "train") for k in set(new[part]) | set(old.get(part, {}))
                  if old.get(part, {}).get(k) != new[part].get(k))
    return ", ".join(diff + (["levels"] if old.get("levels") != new["levels"] else []))


def run_study(cfg: LiraConfig, tcfg: TrainConfig, opts: StudyOptions) -> int:
    """Runs the plan (runs finished here or recorded in the report are skipped), writing the
    report after each run; with opts.report_only, only the report."""
    names = opts.configs or list(study_configs(cfg.queries))
    seeds, other_seeds = list(opts.seeds), list(opts.other_seeds)
    plan = study_plan(names, seeds, other_seeds)
    root = tcfg.out
    os.makedirs(root, exist_ok=True)
    manifest = study_manifest(cfg, tcfg, opts)
    path = os.path.join(root, "study-manifest.json")
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        if old != manifest:
            raise ValueError(f"{root} holds a study made with other settings ({manifest_diff(old, manifest)}); "
                             f"use another --out or the same flags")
    else:
        write_json(manifest, path)
    report_dir = opts.report or root
    # runs recorded in the report (e.g. docs/study.json, committed with the code) count
    # as finished too, so a study can go on across machines from its committed report
    reported = {(r["config"], r["seed"]): r for r in read_study_report(report_dir, manifest)}
    log(f"[study] {len(plan)} runs in {root}: " + ", ".join(f"{n}/{s}" for n, s in plan))
    records, t0, ran = [], time.perf_counter(), 0
    for k, (name, seed) in enumerate(plan):
        c = replace(cfg, **study_configs(cfg.queries)[name])
        t = replace(tcfg, seed=seed, out=os.path.join(root, f"{name}-seed{seed}"))
        record_path = os.path.join(t.out, "study-record.json")
        if os.path.exists(record_path) or (name, seed) in reported:
            if os.path.exists(record_path):
                with open(record_path) as f:
                    records.append(json.load(f))
            else:
                records.append(reported[(name, seed)])
            log(f"[study] {k + 1}/{len(plan)} {name} seed {seed}: done earlier, skipped")
            continue
        if opts.report_only:
            continue
        os.makedirs(t.out, exist_ok=True)
        lock = os.path.join(t.out, "study-run.lock")  # two studies side by side: one per run
        held = sim.try_lock(lock)
        if held is None:
            log(f"[study] {k + 1}/{len(plan)} {name} seed {seed}: another process is running "
                f"it; skipped (its report has it when it ends)")
            continue
        try:
            if os.path.exists(record_path):  # finished by another process since the check
                with open(record_path) as f:
                    records.append(json.load(f))
                continue
            record = study_run(name, c, t, opts, k, len(plan))
        finally:
            held.release()
        records.append(record)
        write_study_report(records, report_dir, manifest)
        ran += 1
        per_run = (time.perf_counter() - t0) / ran
        left = len(plan) - k - 1
        log(f"[study] {k + 1}/{len(plan)} {name} seed {seed}: nominal "
            f"{record['nominal']['successes']}/{record['nominal']['episodes']}, elapsed "
            f"{time.perf_counter() - t0:.0f}s, ETA {left * per_run:.0f}s")
    report = write_study_report(records, report_dir, manifest)
    log("\n" + report)
    return 0


def study_run(name: str, c: LiraConfig, t: TrainConfig, opts: StudyOptions, k: int,
              n: int) -> dict:
    """Run k of n: trains (or resumes its checkpoint), evaluates, writes study-record.json."""
    resume = "" if os.path.exists(os.path.join(t.out, "checkpoint.pt")) else None
    log(f"\n[study] {k + 1}/{n} {name} seed {t.seed}" +
        (" (resuming its checkpoint)" if resume is not None else ""))
    t_run = time.perf_counter()
    metrics = train.run_one(c, t, RunOptions(resume=resume, finished_ok=True, diagnose=diagnostics(
        opts.levels, opts.suite_episodes)))
    record = study_record(name, c, t, opts, metrics)
    write_json(record, os.path.join(t.out, "study-record.json"))
    log(f"[study] {k + 1}/{n} {name} seed {t.seed}: run {time.perf_counter() - t_run:.0f}s")
    return record


# Statistics ----------------------------------------------------------------------------------

def suite_outcomes(record: dict) -> str:
    """Every perturbation cell's episodes in one fixed order (category, level, episode)."""
    return "".join(record["perturbed_outcomes"][c][lv]
                   for c in sorted(record["perturbed_outcomes"])
                   for lv in sorted(record["perturbed_outcomes"][c], key=int))


def paired_bootstrap(a: dict, b: dict, n_boot: int = 2000, seed: int = 0):
    """95% interval of mean(b) - mean(a), resampling training seeds, then episodes within each
    seed with the same indices for a and b (paired by episode seed).

    a, b: {training seed: 0/1 array over the same episodes}; only seeds in both count.
    Returns (difference, low, high, number of paired seeds)."""
    common = sorted(set(a) & set(b))
    if not common:
        return (float("nan"),) * 3 + (0,)
    diffs = [np.asarray(b[s], float) - np.asarray(a[s], float) for s in common]
    if any(len(d) != len(diffs[0]) or len(d) == 0 for d in diffs):
        raise ValueError("paired_bootstrap: every seed needs the same, non-empty episode list")
    d = np.stack(diffs)  # (seeds, episodes)
    rng = np.random.default_rng(seed)
    S, E = d.shape
    pick_s = rng.integers(S, size=(n_boot, S))  # (n_boot, S)
    pick_e = rng.integers(E, size=(n_boot, S, E))  # (n_boot, S, E)
    boots = d[pick_s[..., None], pick_e].mean(axis=(1, 2))  # (n_boot,)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return float(d.mean()), float(lo), float(hi), S


EVAL_SAME = ("n_action_steps", "eval_steps")  # --paired refuses runs that differ in these


def compare_runs(base: list, other: list) -> str:
    """python study.py --paired BASE... --against OTHER...: nominal success of two sets of
    finished runs (their metrics.json), other - base with paired_bootstrap's interval, runs
    paired by training seed and episodes by episode seed."""
    settings = set()

    def outcomes(dirs, flag):  # {training seed: {episode seed: 0/1}}
        out = {}
        for d in dirs:
            path = os.path.join(d, "metrics.json")
            if not os.path.isfile(path):
                raise ValueError(f"{flag} {d}: no metrics.json there (not a finished run)")
            try:
                with open(path) as f:
                    m = json.load(f)
                seed, episodes = m["train_config"]["seed"], m["episodes"]
                settings.add(", ".join(f"{k} {m['train_config'].get(k)}" for k in EVAL_SAME))
            except (ValueError, KeyError, TypeError) as e:
                raise ValueError(f"{flag} {path}: not a training run's metrics.json ({e!r}; an "
                                 f"--eval-only folder?)") from None
            if seed in out:
                raise ValueError(f"{flag}: two runs of training seed {seed}; give one per seed")
            out[seed] = {e["seed"]: float(e["success"]) for e in episodes}
        return out
    a, b = outcomes(base, "--paired"), outcomes(other, "--against")
    if len(settings) > 1:
        raise ValueError(f"--paired and --against: runs evaluated with other settings: "
                         f"{' / '.join(sorted(settings))}")
    if set(a) != set(b):
        raise ValueError(f"--paired and --against: expected the same training seeds, got "
                         f"{sorted(a)} and {sorted(b)}")
    for s in a:
        if a[s].keys() != b[s].keys():
            raise ValueError(f"--paired and --against: the runs of training seed {s} were "
                             f"evaluated on other episode seeds")
    common = sorted(a)
    pa = {s: [a[s][e] for e in sorted(a[s])] for s in common}
    pb = {s: [b[s][e] for e in sorted(a[s])] for s in common}
    diff, lo, hi, n = paired_bootstrap(pa, pb)
    per_seed = "  ".join(f"{s}: {100 * np.mean(pa[s]):.0f} -> {100 * np.mean(pb[s]):.0f}"
                         for s in common)
    return (f"[paired] nominal success per training seed, --paired -> --against: {per_seed}\n"
            f"[paired] --against - --paired: {100 * diff:+.1f} points, 95% [{100 * lo:+.1f}, "
            f"{100 * hi:+.1f}] (paired bootstrap over {n} seed{'s' * (n != 1)}, then episodes)")


def study_stats(records: list, names: list) -> dict:
    by = {n: [r for r in records if r["config"] == n] for n in names}
    base = {r["seed"]: np.array([int(c) for c in r["nominal_outcomes"]]) for r in by.get("one-to-one", [])}
    base_suite = {r["seed"]: np.array([int(c) for c in suite_outcomes(r)])
                  for r in by.get("one-to-one", [])}
    step1_outcomes = lambda runs: {r["seed"]: np.array([c != "0" for c in r["nominal_steps"]],
                                                        dtype=int) for r in runs}
    base1 = step1_outcomes([r for r in by.get("one-to-one", []) if "nominal_steps" in r])
    stats = {}
    for n, runs in by.items():
        if not runs:
            continue
        k = sum(r["nominal"]["successes"] for r in runs)
        e = sum(r["nominal"]["episodes"] for r in runs)
        suite = [suite_outcomes(r) for r in runs]
        ks, es = sum(x.count("1") for x in suite), sum(len(x) for x in suite)
        cats = {}
        for r in runs:
            for c, row_c in r["perturbed"].items():
                for lv, x in row_c.items():
                    got = cats.setdefault(c, [0, 0])
                    got[0], got[1] = got[0] + x["successes"], got[1] + x["episodes"]
        grounding = [sum(r["grounding"][f] for r in runs if r.get("grounding"))
                     for f in ("successes", "episodes")]
        row = {"seeds": [r["seed"] for r in runs], "nominal": [k, e, *sim.wilson(k, e)],
               "per_category": cats, "grounding": grounding,
               "nominal_per_seed": [r["nominal"]["successes"] / r["nominal"]["episodes"] for r in runs],
               "suite": [ks, es, *sim.wilson(ks, es)] if es else None,
               "suite_per_seed": [x.count("1") / len(x) for x in suite if x]}
        if all("nominal_steps" in r for r in runs):  # two-step: Step 1 beside the nominal (Step 2)
            ones = step1_outcomes(runs)
            k1 = int(sum(x.sum() for x in ones.values()))
            row["step1"] = [k1, e, *sim.wilson(k1, e)]
            row["step1_per_seed"] = [float(x.mean()) for x in ones.values()]
            if n != "one-to-one" and base1:
                row["diff_step1"] = paired_bootstrap(base1, ones)
        if n != "one-to-one" and base:
            nom = {r["seed"]: np.array([int(c) for c in r["nominal_outcomes"]]) for r in runs}
            sui = {r["seed"]: np.array([int(c) for c in suite_outcomes(r)]) for r in runs}
            row["diff_nominal"] = paired_bootstrap(base, nom)
            row["diff_suite"] = paired_bootstrap(base_suite, sui) if es else None
        stats[n] = row
    return stats


# The report: docs/study.json, docs/study.png, one attention heatmap per configuration ---------

def read_study_report(report_dir: str, manifest: dict) -> list:
    """The runs of report_dir/study.json, if it was made with the same settings (else refused)."""
    path = os.path.join(report_dir, "study.json")
    if not os.path.exists(path):
        return []
    try:
        with open(path) as f:
            report = json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a study report ({type(e).__name__}); move it away") from None
    old = report.get("manifest") or {}
    if old != manifest:
        at = f"; its runs used commit {report['commit'][:12]}: re-run it there" if report.get("commit") else ""
        raise ValueError(f"{path} holds a study made with other settings ({manifest_diff(old, manifest)}){at}; "
                         f"use another --report or the same flags")
    return report["runs"]


def write_study_report(records: list, report_dir: str, manifest: dict) -> str:
    """study.json (every run so far: this process's and those already in the report, so that
    studies run side by side into one report do not erase each other), study.md, study.png and
    an attention heatmap per configuration."""
    os.makedirs(report_dir, exist_ok=True)
    runs = {(r["config"], r["seed"]): r for r in read_study_report(report_dir, manifest)}
    runs.update({(r["config"], r["seed"]): r for r in records})
    order = list(study_configs(1))
    records = sorted(runs.values(), key=lambda r: (order.index(r["config"]), r["seed"]))
    names = [n for n in order if any(r["config"] == n for r in records)]
    stats = study_stats(records, names)
    by_distance = attention_by_distance(records)
    commits = sorted({r.get("versions", {}).get("commit", "unknown") for r in records})
    write_json({"commit": commits[0] if len(commits) == 1 else commits,  # what its runs used
                "manifest": manifest, "runs": records, "stats": stats,
                "attention_by_distance": by_distance, "versions": versions()},
               os.path.join(report_dir, "study.json"))
    draw_study_png(stats, os.path.join(report_dir, "study.png"))
    for n in names:
        runs_n = [r for r in records if r["config"] == n and r["attention_mass"]]
        if runs_n:
            draw_attention_heatmap(n, runs_n, os.path.join(report_dir, f"attention-{n}.png"))
    text = "\n\n".join([format_study(stats), format_beside_paper(stats),
                        format_attention_by_distance(by_distance)])
    with open(os.path.join(report_dir, "study.md"), "w") as f:
        f.write(text + "\n")
    return text


def format_study(stats: dict) -> str:
    def pct(x):
        return f"{100 * x:.1f}"

    def diff(d):
        if not d or d[3] == 0:
            return "-"
        verdict = "" if d[1] > 0 or d[2] < 0 else ", covers 0"
        return (f"{100 * d[0]:+.1f} [{100 * d[1]:+.1f}, {100 * d[2]:+.1f}] "
                f"({d[3]} paired seed{'s' if d[3] > 1 else ''}{verdict})")
    lines = ["| configuration | seeds | nominal (pooled, Wilson 95%) | per seed | vs one-to-one "
             "(paired, bootstrap 95%) | suite average | per seed | vs one-to-one |",
             "|---|---|---|---|---|---|---|---|"]
    for n, r in stats.items():
        k, e, lo, hi = r["nominal"]
        nom = f"{k}/{e} = {pct(k / e)} [{pct(lo)}, {pct(hi)}]"
        if r["suite"]:
            ks, es, slo, shi = r["suite"]
            sui = f"{pct(ks / es)} [{pct(slo)}, {pct(shi)}] (n={es})"
        else:
            sui = "-"
        lines.append(f"| {n} | {len(r['seeds'])} | {nom} | "
                     f"{' / '.join(pct(x) for x in r['nominal_per_seed'])} | "
                     f"{diff(r.get('diff_nominal'))} | {sui} | "
                     f"{' / '.join(pct(x) for x in r['suite_per_seed'])} | "
                     f"{diff(r.get('diff_suite'))} |")
    if any("step1" in r for r in stats.values()):  # the two-step task: the nominal is Step 2
        lines += ["", "Two-step task: the nominal success above is Step 2 (both cubes on the plate); "
                  "Step 1 is the first cube on it.",
                  "", "| configuration | Step 1 (pooled, Wilson 95%) | per seed | vs one-to-one "
                  "(paired, bootstrap 95%) |", "|---|---|---|---|"]
        for n, r in stats.items():
            if "step1" in r:
                k, e, lo, hi = r["step1"]
                lines.append(f"| {n} | {k}/{e} = {pct(k / e)} [{pct(lo)}, {pct(hi)}] | "
                             f"{' / '.join(pct(x) for x in r['step1_per_seed'])} | "
                             f"{diff(r.get('diff_step1'))} |")
    cats = sorted({c for r in stats.values() for c in r["per_category"]}, key=sim.CATEGORIES.index)
    if cats:
        lines += ["", "| configuration | " + " | ".join(cats) + " | grounding control |",
                  "|---|" + "---|" * (len(cats) + 1)]
        for n, r in stats.items():
            pc = r["per_category"]
            g = r["grounding"]
            lines.append(f"| {n} | " + " | ".join(
                f"{pct(pc[c][0] / pc[c][1])}" if c in pc and pc[c][1] else "-" for c in cats) +
                f" | {pct(g[0] / g[1]) if g[1] else '-'} |")
    return "\n".join(lines)


def attention_by_distance(records: list) -> dict:
    """Where each configuration's routed branch looks, relative to the PFB: the branch's
    attention share on the matched layer (l = i), on layers at |l - i| = 1, on layers farther
    away, and on E^p, averaged over PFBs and then over seeds. The four sum to 1 per PFB. It says
    whether a wide window (e.g. global) still attends locally."""
    out = {}
    for r in records:
        if not r["attention_mass"]:
            continue
        per_pfb = []
        for i, m in enumerate(r["attention_mass"]):
            near = [0.0, 0.0, 0.0]  # matched, distance 1, distance >= 2
            for l, share in m["layers"].items():
                near[min(abs(int(l) - i), 2)] += share
            per_pfb.append(near + [m["proprio"]])
        out.setdefault(r["config"], []).append(np.mean(per_pfb, axis=0))  # (4,)
    return {n: [float(x) for x in np.mean(v, axis=0)] + [len(v)] for n, v in out.items()}


def format_attention_by_distance(rows: dict) -> str:
    """attention_by_distance's rows as a markdown table."""
    lines = ["| configuration | matched layer (l = i) | distance 1 (l = i +- 1) | distance >= 2 | E^p "
             "| seeds |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {n} | {a:.2f} | {b:.2f} | {c:.2f} | {p:.2f} | {k} |"
              for n, (a, b, c, p, k) in rows.items()]
    return "\n".join(lines)


# The paper's LIBERO-Long success (%) that the study's configurations are set beside.
PAPER_WINDOW = {"one-to-one": 95.4, "two-layer": 96.2, "lira": 97.6, "four-layer": 96.4,
                "global": 93.7}  # Table tab:window_width (one-to-one = "matched layer")
PAPER_BUDGET = {"last-layer": "90.2 (64 queries = M)",  # Table tab:query_budget
                "last-layer-3M": "91.2 / 92.8 (128 / 256 queries; 3M = 192 not run)",
                "lira": "97.6 (64 queries)"}


def format_beside_paper(stats: dict) -> str:
    """The window-width and query-budget tables: the paper's figure, then this study's pooled
    nominal and suite-average success (%) with the number of seeds; '-' where a configuration
    has no run yet."""
    def here(n, key):
        r = stats.get(n)
        if not r or not r.get(key):
            return "-"
        k, e = r[key][0], r[key][1]
        return f"{100 * k / e:.1f} ({len(r['seeds'])})"
    blocks = []
    for title, paper in (("window width", PAPER_WINDOW), ("query budget", PAPER_BUDGET)):
        names = list(paper)
        blocks.append("\n".join([
            f"| {title} | " + " | ".join(names) + " |",
            "|---|" + "---|" * len(names),
            "| paper, LIBERO-Long | " + " | ".join(str(paper[n]) for n in names) + " |",
            "| here, nominal (seeds) | " + " | ".join(here(n, "nominal") for n in names) + " |",
            "| here, suite average (seeds) | " + " | ".join(here(n, "suite") for n in names) + " |"]))
    return "\n\n".join(blocks)


def draw_study_png(stats: dict, path: str):
    """Success per configuration with Wilson intervals: nominal (dark) and suite average."""
    from PIL import Image, ImageDraw
    W, H, pad, top = 120 + 110 * max(1, len(stats)), 360, 50, 30
    img = Image.new("RGB", (W, H), "white")
    draw = ImageDraw.Draw(img)
    y0, y1 = H - pad, top + 10

    def y(v):
        return y0 - (y0 - y1) * v
    for v in (0, 0.25, 0.5, 0.75, 1.0):
        draw.line([(pad, y(v)), (W - 10, y(v))], fill=(225, 225, 225))
        draw.text((8, y(v) - 6), f"{int(100 * v)}%", fill="black")
    draw.text((pad, 8), "success: nominal (dark) and suite average (light), Wilson 95%",
              fill="black")
    for j, (n, r) in enumerate(stats.items()):
        x = pad + 20 + 110 * j
        for off, key, colour in ((0, "nominal", (40, 70, 160)), (36, "suite", (150, 180, 230))):
            if not r.get(key):
                continue
            k, e, lo, hi = r[key]
            draw.rectangle([x + off, y(k / e), x + off + 30, y0], fill=colour)
            draw.line([(x + off + 15, y(lo)), (x + off + 15, y(hi))], fill="black", width=2)
        draw.text((x, y0 + 6), n, fill="black")
        draw.text((x, y0 + 20), f"{len(r['seeds'])} seeds", fill=(90, 90, 90))
    img.save(path)


def draw_attention_heatmap(name: str, runs: list, path: str):
    """PFB (rows) x source layer (columns) share of the routed branch, mean over seeds; the last
    columns are E^p's share and tanh(g)."""
    from PIL import Image, ImageDraw
    L = runs[0]["layers"]
    share = np.zeros((L, L))
    proprio, gate = np.zeros(L), np.zeros(L)
    for r in runs:
        for i, m in enumerate(r["attention_mass"]):
            for l, v in m["layers"].items():
                share[i, int(l)] += v / len(runs)
            proprio[i] += m["proprio"] / len(runs)
            gate[i] += r["gate"][i] / len(runs)
    cell, left, top = 44, 60, 50
    img = Image.new("RGB", (left + cell * (L + 2) + 20, top + cell * L + 40), "white")
    draw = ImageDraw.Draw(img)
    draw.text((8, 8), f"{name}: routed attention share, PFB (row) x source layer (col); "
                      f"{len(runs)} seed(s)", fill="black")
    for l in range(L):
        draw.text((left + cell * l + 14, top - 14), f"L{l}", fill="black")
    draw.text((left + cell * L + 10, top - 14), "E^p", fill="black")
    draw.text((left + cell * (L + 1) + 4, top - 14), "tanh g", fill="black")
    for i in range(L):
        draw.text((8, top + cell * i + 16), f"PFB {i}", fill="black")
        for l, v in enumerate(list(share[i]) + [proprio[i]]):
            shade = int(255 * (1 - min(1.0, v)))
            box = [left + cell * l, top + cell * i, left + cell * (l + 1) - 2, top + cell * (i + 1) - 2]
            draw.rectangle(box, fill=(shade, shade, 255))
            draw.text((box[0] + 6, box[1] + 16), f"{v:.2f}", fill="black" if v < 0.6 else "white")
        draw.text((left + cell * (L + 1) + 6, top + cell * i + 16), f"{gate[i]:+.2f}", fill="black")
    img.save(path)


# ---------------------------------------------------------------------------------------------
# python study.py --profile: where the time goes (a benchmark, not a test)
# ---------------------------------------------------------------------------------------------

class Stopwatch:
    """Accumulates seconds per named phase; `with sw("vlm"): ...` or as module hooks."""

    def __init__(self):
        self.total, self._t0 = {}, {}

    @contextlib.contextmanager
    def __call__(self, name):
        self.start(name)
        try:
            yield
        finally:
            self.stop(name)

    def start(self, name):
        self._t0[name] = time.perf_counter()

    def stop(self, name):
        self.total[name] = self.total.get(name, 0.0) + time.perf_counter() - self._t0.pop(name)

    def hook(self, module: nn.Module, name: str):
        """Times every forward of module under name (CPU: kernels are synchronous)."""
        module.register_forward_pre_hook(lambda *a: self.start(name))
        module.register_forward_hook(lambda *a: self.stop(name))


def profile_demos(sim_cfg: sim.SimConfig, tcfg: TrainConfig, n: int) -> dict:
    """Seconds per frame of demo collection, split into physics, render, expert, and the
    transfer from the workers plus the save and reload of the cache."""
    env = sim.PickPlaceEnv(sim_cfg)
    sw, frames = Stopwatch(), 0
    render = env._render

    def timed_render(camera):
        with sw("render"):
            return render(camera)
    env._render = timed_render  # profiling only: time the renders inside env.step
    rng = np.random.default_rng(0)
    for seed in tcfg.demo_seeds[:n]:
        with sw("reset"):
            env.reset(seed=int(seed))
        done = False
        while not done:
            with sw("expert"):
                a = sim.expert_action(env)
            a[:3] = np.clip(a[:3] + rng.normal(0, tcfg.demo_noise, 3), -1, 1)
            with sw("step"):
                _, _, term, trunc, _ = env.step(a)
            frames, done = frames + 1, term or trunc
    env.close()
    out = {"physics": sw.total["step"] - sw.total.get("render", 0.0),
           "render": sw.total.get("render", 0.0), "expert": sw.total["expert"],
           "reset": sw.total["reset"]}
    t0 = time.perf_counter()
    episodes = sim.collect_demos(n, tcfg.demo_seeds.start, cfg=sim_cfg, noise=tcfg.demo_noise,
                                 workers=tcfg.workers)
    wall = time.perf_counter() - t0
    flat = {k: np.concatenate([e[k] for e in episodes]) for k in sim.DEMO_KEYS}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        np.savez(os.path.join(tmp, "d.npz"), **flat)
        with np.load(os.path.join(tmp, "d.npz")) as data:
            _ = {k: data[k] for k in data.files}
        out["save+reload"] = time.perf_counter() - t0
    out["workers_wall"] = wall
    return {"per_frame_ms": {k: 1e3 * v / frames for k, v in out.items()}, "frames": frames,
            "episodes": n}


DECODER_PARTS = {  # --profile's split of the decoder forward: its modules, per PFB
    "task k, v": ("ln_task", "kv_task"), "window k, v": ("ln_query", "kv_query"),
    "X q, k, v": ("q", "kv_self"), "out proj": ("proj",), "FFN": ("ffn",), "block LNs": ("ln1", "ln2")}


def profile_training(cfg: LiraConfig, tcfg: TrainConfig, data: train.ChunkDataset, steps: int,
                     device) -> dict:
    """Milliseconds per training step, split into data, vision, VLM (both absent with --vlm
    cached: its features are cached first, as train.py does), decoder, heads+loss, backward and
    optimizer (means: medians would hide the data stalls), and the decoder's forward split by
    DECODER_PARTS. The step timed is train.train_step, the loop's own, with the loop's
    optimiser (train.make_optimizer)."""
    policy = train.make_policy(cfg, tcfg, data.d).to(device)
    if tcfg.vlm == "cached" and data.features is None:
        data.cache_features(policy, device, queries=tcfg.lira_queries == "frozen")
    sw = Stopwatch()
    for cam in policy.vlm.cameras:
        sw.hook(cam, "vision")
    sw.hook(policy.vlm, "vlm+vision")
    sw.hook(policy.decoder, "decoder")
    sw.hook(policy, "forward")
    for block in policy.decoder.blocks:
        sw.hook(block.bridge, "bridge")
        for part, names in DECODER_PARTS.items():
            for name in names:
                sw.hook(getattr(block.bridge, name, None) or getattr(block, name), part)
    opt = train.make_optimizer(policy, tcfg, device)
    sampler, warm = torch.Generator().manual_seed(0), 5
    for step in range(steps + warm):
        if step == warm:  # the first steps allocate and warm caches: not timed
            sw.total.clear()
            t_start = time.perf_counter()
        with sw("data"):
            batch = train.next_batch(data, tcfg, sampler, device)
        train.train_step(policy, opt, batch, tcfg.lr, tcfg, timer=sw)
    wall = 1e3 * (time.perf_counter() - t_start) / steps
    t = {k: 1e3 * v / steps for k, v in sw.total.items()}
    vision, vlm = t.get("vision", 0.0), t.get("vlm+vision", 0.0)
    split = {"data": t["data"], **({"vision": vision, "vlm": vlm - vision} if vlm else {}),
             "decoder": t["decoder"], "heads+loss": t["forward"] - vlm - t["decoder"]}
    split.update({"backward": t["backward"], "optimizer": t["optimizer"]})
    split["other"] = wall - sum(split.values())
    parts = {k: t[k] for k in DECODER_PARTS}  # the bridge's own operations, then the rest
    parts["attention ops"] = t["bridge"] - sum(parts[k] for k in list(DECODER_PARTS)[:4])
    parts["rest"] = t["decoder"] - sum(parts.values())
    return {"ms_per_step": wall, "split_ms": split, "decoder_parts_ms": parts, "steps": steps,
            "batch_size": tcfg.batch_size, "threads": torch.get_num_threads()}


def profile_decoders(cfg: LiraConfig, batch: int, rounds: int = 15, reps: int = 5,
                     seed: int = 0) -> dict:
    """One-to-one's and cfg's routing's decoder forward on the same random conditioning features
    (no VLM), interleaved: each of `rounds` rounds times `reps` forwards of each, in turn, so
    that the machine's drift falls on both. Returns the per-round ratio (cfg / one-to-one) as
    median, min and max, the per-forward milliseconds, and the ratio of keys attended."""
    import lira
    torch.manual_seed(seed)
    cfgs = {"one-to-one": replace(cfg, routing="one-to-one"), cfg.routing: cfg}
    decoders = {k: lira.ActionDecoder(c, lira.routing_windows(c)).eval() for k, c in cfgs.items()}
    inputs = ([torch.randn(batch, cfg.n_task, cfg.width) for _ in range(cfg.layers)],
              torch.randn(batch, cfg.layers, cfg.queries, cfg.width),
              torch.randn(batch, cfg.proprio_dim), torch.ones(batch, cfg.n_task, dtype=torch.bool))
    ms = {k: [] for k in decoders}
    with torch.inference_mode():
        for r in range(rounds + 1):  # round 0 warms up, untimed
            for k, dec in decoders.items():
                t0 = time.perf_counter()
                for _ in range(reps):
                    dec(*inputs)
                if r:
                    ms[k].append(1e3 * (time.perf_counter() - t0) / reps)
    ratios = sorted(b / a for a, b in zip(ms["one-to-one"], ms[cfg.routing]))
    keys = {k: sum(row[3] for row in lira.routing_table(c)) for k, c in cfgs.items()}
    return {"batch": batch, "rounds": rounds, "ms": {k: float(np.median(v)) for k, v in ms.items()},
            "ratio_median": ratios[len(ratios) // 2], "ratio_min": ratios[0],
            "ratio_max": ratios[-1], "key_ratio": keys[cfg.routing] / keys["one-to-one"]}


def run_profile(cfg: LiraConfig, tcfg: TrainConfig, steps: int, n_demos: int) -> int:
    """Demo collection per part, the training step per part, then the same number of steps
    through train.train itself (its logging, history and one checkpoint); profile.json."""
    device = plumbing.pick_device(tcfg.device)
    n = min(tcfg.demos, n_demos)
    log(f"[profile] demo collection: {n} episodes in process (timed per part), then again with "
        f"{tcfg.workers} workers")
    demo = profile_demos(train.sim_config(cfg), tcfg, n)
    for k, v in demo["per_frame_ms"].items():
        log(f"  {k:<14} {v:7.3f} ms/frame")
    data = train.ChunkDataset(train.load_or_collect_demos(train.sim_config(cfg),
                                                          replace(tcfg, demos=n)), cfg)
    log(f"[profile] training step: {steps} steps at batch {tcfg.batch_size}, "
        f"{torch.get_num_threads()} threads, {device}")
    prof = profile_training(cfg, tcfg, data, steps, device)
    for k, v in prof["split_ms"].items():
        log(f"  {k:<14} {v:7.2f} ms")
    log(f"  {'total':<14} {prof['ms_per_step']:7.2f} ms/step; the decoder forward per part:")
    for k, v in prof["decoder_parts_ms"].items():
        log(f"  {k:<14} {v:7.2f} ms")
    with tempfile.TemporaryDirectory() as tmp:
        policy = train.make_policy(cfg, tcfg, data.d).to(device)
        short = replace(tcfg, steps=steps, warmup=1, ckpt_every=steps, log_every=1e9)
        t0 = time.perf_counter()
        train.train(policy, data, cfg, short, device, tmp)
        prof["train_loop_ms_per_step"] = 1e3 * (time.perf_counter() - t0) / steps
    log(f"  {'train() itself':<14} {prof['train_loop_ms_per_step']:7.2f} ms/step (the same number "
        f"of steps, its first steps and one checkpoint included)")
    dec = profile_decoders(cfg, tcfg.batch_size)
    log(f"[profile] decoder forward, batch {dec['batch']}, {dec['rounds']} interleaved rounds: "
        f"one-to-one {dec['ms']['one-to-one']:.2f} ms, {cfg.routing} {dec['ms'][cfg.routing]:.2f} "
        f"ms; ratio {dec['ratio_median']:.3f} (min {dec['ratio_min']:.3f}, max "
        f"{dec['ratio_max']:.3f}) for {dec['key_ratio']:.3f} x the keys attended")
    os.makedirs(tcfg.out, exist_ok=True)
    write_json({"demos": demo, "train_step": prof, "decoder": dec, "config": asdict(cfg),
                "train_config": asdict(tcfg), "versions": versions()},
               os.path.join(tcfg.out, "profile.json"))
    log(f"[profile] wrote {os.path.join(tcfg.out, 'profile.json')}")
    return 0


# ---------------------------------------------------------------------------------------------
# The command line, and docs/cli.md
# ---------------------------------------------------------------------------------------------

WRITE_CLI = "python study.py --write-cli docs/cli.md"
STUDY_FLAGS = {  # study.py's flags that are not config fields
    "configs": dict(nargs="+", metavar="NAME", help=f"configurations to run: "
                    f"{' '.join(study_configs(1))} (default all)"),
    "seeds": dict(type=int, nargs="+", metavar="K", help="seeds of one-to-one and lira "
                  f"(default {plumbing.show(StudyOptions.seeds)})"),
    "other_seeds": dict(type=int, nargs="+", metavar="K", help="seeds of the other "
                        f"configurations (default {plumbing.show(StudyOptions.other_seeds)})"),
    "report": dict(metavar="DIR", help="the report's folder: study.json, .md, .png"
                   " (default OUT)"),
    "report_only": dict(action="store_true", help="rewrite the report from the finished runs "
                        "and the report's study.json; run nothing"),
    "smoke": dict(action="store_true", help="tiny sizes and counts for tests; flags win"),
    "levels": dict(type=int, nargs="+", metavar="K", help="perturbation levels of every run "
                   f"(default {plumbing.show(StudyOptions.levels)})"),
    "suite_episodes": dict(type=int, metavar="N", help="episodes per suite cell, the first of "
                           "the evaluation seeds (0 = all; default "
                           f"{StudyOptions.suite_episodes}, 1 with --smoke)"),
    "suite": dict(metavar="CHECKPOINT", help="evaluate CHECKPOINT instead, with its own model: "
                  "the nominal episodes, the attention probe and the suite at --levels, beside "
                  "it (default: run the study)"),
    "profile": dict(action="store_true", help="time demo collection, the training step per "
                    "part and the decoder's forward instead (profile.json in OUT)"),
    "profile_steps": dict(type=int, metavar="N", help="training steps that --profile times "
                          "(default 50)"),
    "profile_demos": dict(type=int, metavar="N", help="episodes that --profile times "
                          "(default 20)"),
    "paired": dict(nargs="+", metavar="RUN", help="compare finished runs instead: the run "
                   "folders of the baseline (one per training seed), against --against's "
                   "(default: run the study)"),
    "against": dict(nargs="+", metavar="RUN", help="the run folders compared with --paired's, "
                    "paired by training seed and episode seed (default none)"),
    "drift": dict(type=int, nargs="+", metavar="STEP", help="a run's (--layers, seed 0) LIRA "
                  "Queries at each STEP of its start, to OUT/drift.json (default: none)"),
    "inspect": dict(nargs="+", metavar="CHECKPOINT", help="what each checkpoint's LIRA Queries "
                    "carry per layer, to inspect.json beside it (default: none)"),
    "write_cli": dict(metavar="PATH", help="write the three scripts' flag reference to PATH "
                      "(docs/cli.md) and exit (default: run the study)"),
}
GROUPS = [("study", ("configs", "seeds", "other_seeds", "levels", "suite_episodes", "suite",
                     "report", "report_only", "smoke")),
          ("common", ("task", "layers", "steps", "demos", "out", "threads", "device", "workers",
                      "cache")),
          ("the runs' recipe (LiraConfig, TrainConfig)", (
              "queries", "bridge", "vlm", "vlm_checkpoint", "lira_queries", "batch_size",
              "lr", "demo_noise", "eval_episodes")),
          ("profiler and docs", ("profile", "profile_steps", "profile_demos", "paired",
                                 "against", "inspect", "drift", "write_cli"))]
SKIP = ("routing", "radius", "seed")  # the study sets them per run
SMOKE = {"image_size": 32, "width": 32, "heads": 2, "mlp_hidden": 64, "decoder_width": 32,
         "decoder_heads": 2, "decoder_mlp_hidden": 64, "keypoints": 4, "demos": 3, "steps": 6,
         "batch_size": 4, "eval_episodes": 2, "eval_batch": 2,
         "workers": 1, "ckpt_every": 3, "warmup": 2, "log_every": 100.0, "eval_steps": 12,
         "vlm": "scratch"}


def presets(smoke: bool = False) -> tuple:
    """The study's (LiraConfig, TrainConfig) before flags: the tiny presets with L = 8 (r = 1
    then covers 3 of 8 layers: "local" means something), OUT runs/study; with smoke, SMOKE's
    sizes on top."""
    cfg = LiraConfig.tiny(layers=8)
    tcfg = TrainConfig.tiny(out="runs/study")
    if not smoke:
        return cfg, tcfg
    return tuple(replace(p, **{f.name: SMOKE[f.name] for f in fields(p) if f.name in SMOKE})
                 for p in (cfg, tcfg))


def build_parser() -> plumbing.Parser:
    p = plumbing.Parser(prog="study.py", description="\n\n".join(__doc__.split("\n\n")[:2]),
                     formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False,
                     usage="%(prog)s [-h] [--FLAG VALUE ...]")
    plumbing.add_flags(p, GROUPS, STUDY_FLAGS, presets(), skip=SKIP)
    p._option_string_actions["--set"].help = ("set a config field without a flag of its own "
                                              "(repeatable; defaults in docs/cli.md): " +
                                              ", ".join(p.settable))
    return p


def mode_rules(a) -> list:
    """study.py's table: [(a combination of flags, the flags it does not read, why)]."""
    study = {"configs", "seeds", "other_seeds", "levels", "report", "report_only",
             "suite_episodes"}
    evaluation = {f.name for f in fields(TrainConfig) if f.metadata["group"] == "evaluation"}
    suite_reads = evaluation | {"suite", "levels", "suite_episodes", "smoke", "out", "device",
                                "threads", "log_every"}
    return [(a.write_cli, set(vars(a)) - {"write_cli"}, "--write-cli only writes the reference"),
            (a.suite, set(vars(a)) - suite_reads, "--suite takes the model and its training from "
             "the checkpoint"),
            (a.paired or a.against, set(vars(a)) - {"paired", "against"},
             "--paired compares finished runs and runs nothing"),
            (a.inspect, set(vars(a)) - {"inspect", "device", "threads"},
             "--inspect reads the checkpoints' own models and runs nothing"),
            (a.profile, study | evaluation | {"steps", "warmup", "ckpt_every", "log_every"},
             "--profile times demos and training steps and runs no study"),
            (not a.profile, {"profile_steps", "profile_demos"}, "they size --profile"),
            (a.drift, study | evaluation, "--drift trains the first steps of one run only"),
            (a.report_only, {"threads", "device", "workers", "cache", "log_every"},
             "--report-only rewrites the report and runs nothing")]


def cli_markdown() -> str:
    """docs/cli.md: every flag of train.py, pretrain.py and study.py, group by group, with its
    help and the default that applies, as --help prints them."""
    lines = ["# Command-line flags", "", f"Generated by `{WRITE_CLI}` from the parsers of "
             "train.py, pretrain.py and study.py (test_cli_reference_is_current checks it); do "
             "not edit it by hand. The help of a config flag is its field's metadata in "
             "lira.LiraConfig, train.TrainConfig or pretrain.PretrainConfig; a field without a "
             "flag of its own is set with `--set NAME=VALUE`."]
    import pretrain
    for parser in (train.build_parser(), pretrain.build_parser(), build_parser()):
        lines += ["", f"## python {parser.prog}", "", "```", parser.description, "```"]
        formatter = parser._get_formatter()
        for group in parser._action_groups:
            actions = [a for a in group._group_actions if a.dest != "help"]
            if actions:
                lines += ["", f"### {group.title}", "", "| flag | what it does |", "|---|---|"]
                lines += [f"| `{formatter._format_action_invocation(a)}` | "
                          f"{a.help.replace('%%', '%').replace('|', '/')} |" for a in actions]
    return "\n".join(lines) + "\n"


def suite_episodes(args) -> int:
    return args.suite_episodes if args.suite_episodes is not None else (
        1 if args.smoke else StudyOptions.suite_episodes)


def evaluate_suite(args) -> int:
    """--suite CHECKPOINT: train.py's --eval-only with this study's diagnostics, into the
    checkpoint's folder unless --out."""
    if not os.path.isfile(args.suite):
        raise FileNotFoundError(f"--suite {args.suite}: no such checkpoint file")
    opts = StudyOptions(levels=tuple(args.levels or StudyOptions.levels),
                        suite_episodes=suite_episodes(args))
    _, tcfg = plumbing.configs_from_args(args, presets(args.smoke))
    tcfg = replace(tcfg, out=args.out or os.path.dirname(os.path.abspath(args.suite)))
    plumbing.check_machine(tcfg, cache=False)
    if tcfg.threads:
        torch.set_num_threads(tcfg.threads)
    tag = f"-suite-L{''.join(map(str, opts.levels))}-n{opts.suite_episodes}"
    m = train.evaluate_checkpoint(tcfg, RunOptions(eval_only=args.suite, diagnose=diagnostics(
        opts.levels, opts.suite_episodes)), tag)
    log(train.summary(m))
    return 0


def parse(args):
    """(cfg, tcfg, StudyOptions) from the parsed flags, or ValueError naming the flag to change."""
    try:
        return parse_flags(args)
    except ValueError as e:
        raise plumbing.flag_error(e, args) from None


def parse_flags(args):
    implied = {k: v for k, v in train.TASK_DEFAULTS.get(args.task, {}).items()
               if not (args.smoke and k in SMOKE)}  # --smoke's sizes and steps stay
    cfg, tcfg = plumbing.configs_from_args(args, presets(args.smoke), implied)
    names = list(study_configs(cfg.queries))
    unknown = [n for n in args.configs or () if n not in names]
    if unknown:
        raise ValueError(f"--configs {' '.join(unknown)}: unknown; expected some of "
                         f"{' '.join(names)}")
    opts = StudyOptions(tuple(args.configs or ()), tuple(args.seeds or StudyOptions.seeds),
                        tuple(args.other_seeds or StudyOptions.other_seeds), args.report or "",
                        args.report_only, tuple(args.levels or StudyOptions.levels),
                        suite_episodes(args))
    for flag, seeds in (("--seeds", opts.seeds), ("--other-seeds", opts.other_seeds)):
        for s in seeds:  # validates every seed before any work
            try:
                replace(tcfg, seed=s)
            except ValueError as e:
                raise ValueError(f"{flag} {s}: {str(e).partition(': ')[2]}") from None
    if any(s < 0 for s in args.drift or ()):
        raise ValueError(f"--drift {' '.join(map(str, args.drift))}: expected steps >= 0")
    if min(args.profile_steps or 1, args.profile_demos or 1) < 1 or 0 in (args.profile_steps,
                                                                         args.profile_demos):
        bad = [f"--{k.replace('_', '-')} {v}" for k, v in (("profile_steps", args.profile_steps),
               ("profile_demos", args.profile_demos)) if v is not None and v < 1]
        raise ValueError(f"{' '.join(bad)}: expected a positive integer")
    plumbing.check_machine(tcfg, cache=not args.report_only)
    train.check_run(cfg, tcfg)
    return cfg, tcfg, opts


def main(argv=None) -> int:
    plumbing.code_commit()  # the code this study's runs are made of, read before they start
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help (0), or a flag argparse refused (2, said in one line)
        return e.code

    def work():
        plumbing.refuse_ignored(args, mode_rules(args))
        if args.write_cli:
            with open(args.write_cli, "w") as f:
                f.write(cli_markdown())
            log(f"[docs] wrote {args.write_cli}")
            return 0
        if args.paired or args.against:
            if not (args.paired and args.against):
                raise ValueError("--paired and --against go together: the run folders of each")
            log(compare_runs(args.paired, args.against))
            return 0
        if args.suite:
            return evaluate_suite(args)
        if args.inspect:
            if args.threads:
                torch.set_num_threads(args.threads)
            return inspect_checkpoints(args.inspect, plumbing.pick_device(args.device or "auto"))
        cfg, tcfg, opts = parse(args)
        if tcfg.threads:
            torch.set_num_threads(tcfg.threads)
        if args.profile:
            return run_profile(cfg, tcfg, args.profile_steps or 50, args.profile_demos or 20)
        if args.drift:
            return query_drift(cfg, tcfg, args.drift)
        return run_study(cfg, tcfg, opts)
    out = args.out or presets()[1].out
    return plumbing.exit_code("study.py", work, lambda: plumbing.interrupted_state("", True) if args.suite
                           else f"finished runs are kept under {out}; the same command resumes "
                           f"the study")


if __name__ == "__main__":
    sys.exit(main())
