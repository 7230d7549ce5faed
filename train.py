"""train.py: scripted demos -> a trained LIRA policy -> its closed-loop success rate, in one run.

    python train.py --tiny                      # demos, training, evaluation (a laptop CPU)
    python train.py --tiny --routing one-to-one --out runs/one-to-one    # VLA-Adapter's routing
    python train.py --tiny --resume             # continue runs/tiny/checkpoint.pt
    python train.py --eval-only runs/tiny/checkpoint.pt   # evaluate a trained policy again
    python train.py --tiny --set warmup=100     # any field without a flag of its own

The recipe is the paper's loss alone (Eq. 3) on a VLM stand-in pretrained to say where things
are (pretrain.py; docs/tinyvlm-L4.pt). --vlm cached keeps its layers frozen, so every demo
frame's task-token features are computed once; --lira-queries frozen (the default) freezes its
LIRA Queries too, and each step trains the decoder alone; tuned and fresh train the queries by
Eq. 3 as the paper does, each step running them alone through the frozen layers. The paper
also trains the VLM itself (LoRA): here only --vlm scratch trains a VLM, from scratch.

In the order it runs: TrainConfig; 1. demos; 2. the dataset of frames and their H-action
chunks, and the feature cache; 3. training: train_step, the loop, checkpoints, the pretrained
VLM; 4. closed-loop evaluation on seeds no training run uses (the perturbation suite is
study.py's); 5. the run; 6. the command line. The plumbing it shares with pretrain.py and
study.py (flags, exit codes, locks, atomic writes) is plumbing.py's.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
import torch
import torch.nn as nn

import lira
import plumbing
import sim
from lira import LiraConfig, LiraPolicy
from plumbing import Progress, TrainingFailed, log, show

# --task two-step's own defaults, where no flag gives the field: the VLM pretrained on its
# instructions, whose FiLM reads the words in their order, and twice the steps for its 2.4 times
# the frames (docs/two-step.md)
TASK_DEFAULTS = {"two-step": {"vlm_checkpoint": "docs/tinyvlm-two-L{layers}.pt",
                              "film_words": "attention", "steps": 7000}}
MAX_SEED = (2**31 - 1) // 100_000 - 1  # the largest --seed whose demo seeds fit in int32
VLM_MODES = ("cached", "scratch")  # the pretrained VLM frozen, or a VLM trained with the policy
QUERY_MODES = ("frozen", "tuned", "fresh")  # --vlm cached's LIRA Queries (TrainConfig.lira_queries)
_opt = plumbing.opt  # a field with its --help line, flag group and allowed values


@dataclass
class TrainConfig:
    """Demos, training, evaluation. Class defaults are the tiny preset (TrainConfig.tiny())."""
    # --- seeds and data ---------------------------------------------------------------------
    seed: int = _opt(0, "seeds torch, the sampler and the demos (seed*100000 + j)", "common", 0)
    task: str = _opt("pick-place", "pick-place (one cube), or two-step (two, in order; its own "
                     "defaults: docs/two-step.md)", "common", choices=sim.TASKS)
    demos: int = _opt(500, "scripted-expert episodes to train on", "common", 1)
    demo_noise: float = _opt(0.3, "std of the noise on executed demo actions (DART)", low=0,
                             high=1.0)
    workers: int = _opt(2, "processes collecting demos", low=0)
    cache: str = _opt(".cache/demos", "demo cache directory")
    # --- optimisation -----------------------------------------------------------------------
    steps: int = _opt(3500, "training steps (--task two-step: 7000)", "common", 1)
    batch_size: int = _opt(64, "frames per batch, all processes together", low=1)
    lr: float = _opt(3e-3, "peak AdamW learning rate")
    weight_decay: float = _opt(0.01, "AdamW weight decay of the matrices", low=0)
    warmup: int = _opt(100, "linear warm-up steps, then cosine decay to lr/10", low=0)
    grad_clip: float = _opt(1.0, "gradient-norm clip (0 = off)", low=0)
    ema: float = _opt(0.998, "decay of the weights' moving average evaluated and saved (0 = the "
                      "last weights)", low=0, high=0.9999)
    procs: int = _opt(0, "data-parallel training processes, each its share of a batch (0 = "
                      "min(2, --threads or the cores) on a CPU, 1 on a GPU)", "common", 0)
    ckpt_every: int = _opt(500, "steps between checkpoints (and one at the end)", low=1)
    vlm: str = _opt("cached", "the VLM: cached (pretrain.py's, frozen: each frame's task-token "
                    "features computed once) or scratch (trained with the policy)",
                    choices=VLM_MODES)
    vlm_checkpoint: str = _opt("docs/tinyvlm-L{layers}.pt", "the pretrained VLM of --vlm cached; "
                               "{layers} is replaced by L")
    lira_queries: str = _opt("frozen", "--vlm cached's LIRA Queries: frozen (pretrained), tuned "
                             "(pretrained, then trained by Eq. 3) or fresh (new, any M, trained)",
                             choices=QUERY_MODES)
    query_lr: float = _opt(0.0, "the LIRA Queries' peak learning rate (0 = --lr)", low=0)
    # --- evaluation ---------------------------------------------------------------------------
    eval_episodes: int = _opt(100, "closed-loop evaluation episodes", "evaluation", 1)
    eval_seed: int = _opt(10_000_000, "first evaluation seed; never a training seed", "evaluation")
    n_action_steps: int = _opt(4, "actions executed from each predicted chunk", "evaluation", 1)
    eval_batch: int = _opt(25, "environments stepped in lockstep", "evaluation", 1)
    eval_steps: int = _opt(0, "an episode's step limit per pick-and-place (0 = sim's "
                                   "max_steps)", "evaluation", 0)
    # --- where it runs ------------------------------------------------------------------------
    device: str = _opt("auto", "auto (cuda, mps, cpu), cpu, cuda, cuda:K or mps", "common")
    out: str = _opt("runs/tiny", "directory of the run's artifacts", "common")
    threads: int = _opt(0, "torch threads (0 = torch's default)", "common", 0,
                        lambda: os.cpu_count() or 1)
    log_every: float = _opt(5.0, "seconds between progress lines")

    def __post_init__(self):
        plumbing.check_ranges(self)
        for name in ("lr", "log_every"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}={getattr(self, name)}: expected a number > 0")
        for name, high in (("demos", 100_000), ("seed", MAX_SEED),  # MuJoCo's seeds are int32
                           ("eval_seed", 2**31 - 1 - self.eval_episodes)):
            if getattr(self, name) > high:
                raise ValueError(f"{name}={getattr(self, name)}: expected an integer <= {high} "
                                 f"(demo seeds seed*100000 + j, episode seeds below 2^31)")
        if self.procs and self.batch_size % self.procs:
            raise ValueError(f"procs={self.procs}: expected a divisor of --batch-size "
                             f"{self.batch_size} (each process takes an equal share)")
        if self.eval_seed < 0:
            raise ValueError(f"eval_seed={self.eval_seed}: expected an integer >= 0")
        train, evals = self.demo_seeds, range(self.eval_seed, self.eval_seed + self.eval_episodes)
        if max(train.start, evals.start) < min(train.stop, evals.stop):
            raise ValueError(f"evaluation seeds {evals.start}..{evals.stop - 1} overlap the "
                             f"training seeds {train.start}..{train.stop - 1}: change --eval-seed")

    @classmethod
    def tiny(cls, **overrides) -> "TrainConfig":
        """What `python train.py --tiny` runs: 500 demos, 3500 steps of 64 frames on the cached
        pretrained VLM (two processes on a machine with two cores), the weights' average
        evaluated on 100 episodes (docs/recipe.md, Time, measures the schedule)."""
        return cls(**overrides)

    @property
    def demo_seeds(self) -> range:
        return range(self.seed * 100_000, self.seed * 100_000 + self.demos)


# --- 1. Demos ---------------------------------------------------------------------------------

def load_or_collect_demos(sim_cfg: sim.SimConfig, tcfg: TrainConfig) -> dict:
    """sim.cached_demos of this run's demo seeds (seed*100000 + j), with progress lines: the
    episodes flattened into frames, collected once and shared by runs side by side."""
    return sim.cached_demos(tcfg.demos, tcfg.demo_seeds.start, sim_cfg, tcfg.demo_noise,
                            tcfg.workers, tcfg.cache, Progress("demos", tcfg.demos,
                                                               tcfg.log_every), log)


def sim_config(cfg: LiraConfig, tcfg: TrainConfig = None, evaluation=False) -> sim.SimConfig:
    """The scene at the model's image size, of tcfg's task; for evaluation, its step limit."""
    sim_cfg = sim.SimConfig(image_size=cfg.image_size, task=tcfg.task if tcfg else "pick-place")
    if evaluation and tcfg.eval_steps:
        sim_cfg = replace(sim_cfg, max_steps=tcfg.eval_steps)
    return sim_cfg


# --- 2. The dataset: frames and their action chunks, and the feature cache --------------------

class ChunkDataset:
    """Frames of all episodes; a sample is a frame plus the H actions from it (padded by
    repeating the episode's last action past its end)."""

    def __init__(self, demos: dict, cfg: LiraConfig):
        self.d, lengths = demos, demos["lengths"]  # frames of all episodes, concatenated
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        ends = np.repeat(starts + lengths, lengths)  # (frames,) end of each frame's episode
        frame = np.arange(lengths.sum())
        self.chunk_idx = np.minimum(frame[:, None] + np.arange(cfg.chunk), ends[:, None] - 1)
        self.episode = np.repeat(np.arange(len(lengths)), lengths)  # (frames,)
        self.words = lira.tokenize([str(s) for s in demos["instructions"]], cfg.max_words)
        self.n, self.features = int(lengths.sum()), None  # cache_features fills features

    def sample(self, tcfg: TrainConfig, generator: torch.Generator, rank=0, world=1):
        """Frame indices of one training batch (B,), uniform over all frames, from generator;
        with world data-parallel processes, rank's share (B / world,): every rank draws the same
        global batch, so the seed fixes it whatever the number of processes."""
        return torch.randint(self.n, (tcfg.batch_size,), generator=generator).numpy()[rank::world]

    def for_helpers(self) -> "ChunkDataset":
        """What the other data-parallel ranks receive: with the feature cache, without images."""
        helper = object.__new__(ChunkDataset)
        helper.__dict__.update(self.__dict__)
        if self.features is not None:
            helper.d = {k: self.d[k] for k in ("proprio", "actions")}
        return helper

    def batch(self, idx: np.ndarray) -> dict:
        d = self.d
        out = {"proprio": torch.from_numpy(d["proprio"][idx]),  # (B, P)
               "actions": torch.from_numpy(d["actions"][self.chunk_idx[idx]])}  # (B, H, A)
        if self.features is not None:  # --vlm cached: the frozen VLM's, computed once
            t, r, valid = self.features
            out = {**out, "task_hidden": t[idx].float(), "task_valid": valid[idx]}  # (B, L+1, N, D)
            return out if r is None else {**out, "query_feats": r[idx].float()}  # (B, L, M, D)
        return {**out, "agentview": torch.from_numpy(d["agentview"][idx]),  # (B, px, px, 3) uint8
                "wrist": torch.from_numpy(d["wrist"][idx]),
                "words": self.words[self.episode[idx]]}  # (B, max_words)

    @torch.no_grad()
    def cache_features(self, policy: LiraPolicy, device, queries: bool = True,
                       batch: int = 256) -> float:
        """--vlm cached: every frame once through the frozen VLM, kept in float16: the task
        tokens' hidden states entering each layer and leaving the last (T^(l) are the last L),
        and with queries (frozen LIRA Queries) their R^(l) too. Trained queries run their path
        each step over the cache (TinyVLM.query_features). Returns the megabytes kept."""
        policy.eval()
        t, r, valid = [], [], []
        for b in range(0, self.n, batch):
            frames = {k: v.to(device) for k, v in self.batch(np.arange(
                b, min(b + batch, self.n))).items() if k in ("agentview", "wrist", "words")}
            hidden, task_valid, _ = policy.vlm([frames["agentview"], frames["wrist"]],
                                               frames["words"])
            split = [lira.split_features(h, policy.cfg.queries) for h in hidden]  # (T, R) each
            t.append(torch.stack([h for h, _ in split], 1).half().cpu())  # (b, L+1, N, D)
            r.append(torch.stack([q for _, q in split[1:]], 1).half().cpu())  # (b, L, M, D)
            valid.append(task_valid.cpu())
        policy.train()
        self.features = (torch.cat(t), torch.cat(r) if queries else None, torch.cat(valid))
        return sum(x.numel() * x.element_size() for x in self.features if x is not None) / 2**20


# --- 3. Training ------------------------------------------------------------------------------

def lr_at(step: int, tcfg: TrainConfig) -> float:
    """Linear warm-up, then cosine decay from lr to lr/10."""
    if step < tcfg.warmup:
        return tcfg.lr * (step + 1) / tcfg.warmup
    frac = (step - tcfg.warmup) / max(1, tcfg.steps - tcfg.warmup)
    return tcfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))


def next_batch(data: ChunkDataset, tcfg: TrainConfig, sampler: torch.Generator, device,
               rank=0, world=1) -> dict:
    """One training batch on device, its frames drawn from sampler (rank's share of it)."""
    batch = data.batch(data.sample(tcfg, sampler, rank, world) if world > 1 else
                       data.sample(tcfg, sampler))  # pretrain.py's QuestionSet: one process
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v
            for k, v in batch.items()}


def make_optimizer(policy: nn.Module, tcfg: TrainConfig, device) -> torch.optim.AdamW:
    """AdamW (ours: the paper names no optimiser) at one learning rate for every parameter (the
    paper gives one, 1e-4 with LoRA), the LIRA Queries' scaled by query_lr / lr when query_lr is
    set (ours); weight decay on the parameters of 2+ dims only, the queries' too."""
    queries = {id(p) for p in policy.vlm.query.parameters()}
    params = [p for p in policy.parameters() if p.requires_grad and id(p) not in queries]
    scale = tcfg.query_lr / tcfg.lr if tcfg.query_lr else 1.0
    groups = [{"params": [p for p in params if p.dim() >= 2], "weight_decay": tcfg.weight_decay},
              {"params": [p for p in params if p.dim() < 2], "weight_decay": 0.0},
              {"params": [p for p in policy.vlm.query.parameters() if p.requires_grad],
               "weight_decay": tcfg.weight_decay, "lr_scale": scale}]
    fused = device.type in ("cpu", "cuda")  # one kernel for all parameters (same results to 1e-5)
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=tcfg.lr, fused=fused)


def train_step(model: nn.Module, opt, batch: dict, lr: float,
               tcfg: TrainConfig, timer=lambda name: contextlib.nullcontext()) -> dict:
    """One optimisation step (the loop's, and what study.py --profile times): Eq. 3 on the
    batch, backward, (data-parallel) the gradients and loss averaged over the processes, a check
    that the loss is finite, gradient clipping, AdamW at learning rate lr. The gradients live in
    one buffer (plumbing.zeroed_grads). timer(name): a context manager around "backward" and
    "optimizer". Returns forward's info."""
    for group in opt.param_groups:
        group["lr"] = lr * group.get("lr_scale", 1.0)
    params = plumbing.trained(model, opt)
    loss, info = model(batch)
    with timer("backward"):
        grads = plumbing.zeroed_grads(params)  # (n + 1,): the gradients, then the loss
        loss.backward()
        grads[-1] = loss.detach()
        info["loss"] = plumbing.average_over_ranks(grads)[-1].item()
    if not math.isfinite(info["loss"]):
        raise TrainingFailed(f"the loss is {info['loss']}")
    with timer("optimizer"):
        if tcfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(params, tcfg.grad_clip)
        opt.step()
    return info


class EMA:
    """The weights evaluated and saved (ours, as in Diffusion Policy and many robot-learning
    recipes; the paper names none): a moving average of the trained ones, updated after each
    step t with decay min(tcfg.ema, (1 + t) / (10 + t)); ema = 0 keeps the last weights."""
    def __init__(self, policy: nn.Module, decay: float, resume: dict = None):
        self.params, self.decay = [p for p in policy.parameters() if p.requires_grad], decay
        self.average = [p.detach().clone() for p in self.params]
        if resume is not None and "trained_weights" in resume:  # the weights training goes on from
            torch._foreach_copy_([p.data for p in self.params], resume["trained_weights"])

    def update(self, step: int):
        if not self.decay:
            return
        beta = min(self.decay, (1 + step) / (10 + step))
        torch._foreach_lerp_(self.average, [p.detach() for p in self.params], 1 - beta)

    def swap(self):
        """The policy's weights <-> the average (twice: back as they were)."""
        for p, a in zip(self.params, self.average):
            p.data, a.data = a.data, p.data


def train_helper(cfg: LiraConfig, state: dict, tcfg: TrainConfig, data: ChunkDataset,
                 resume: dict):
    """Rank 1.. of a data-parallel run (plumbing.ranks starts it): rank 0's policy, its share of
    each batch, no files; then its share of the nominal evaluation episodes, as rank 0 asks."""
    policy = adapt_vlm(LiraPolicy(cfg), tcfg)
    policy.load_state_dict(state)
    train(policy, data, cfg, tcfg, torch.device("cpu"), None, resume)
    envs = [sim.PickPlaceEnv(sim_config(cfg, tcfg, True)) for _ in range(tcfg.eval_batch)]
    while (seeds := plumbing.my_share()) is not None:
        plumbing.hand_back(evaluate(policy, envs[:len(seeds)], seeds, tcfg, "cpu")["episodes"])


def train(policy, data: ChunkDataset, cfg: LiraConfig, tcfg: TrainConfig, device, out: str,
          resume: dict = None):
    """Trains in place, a checkpoint every ckpt_every steps into out (None: a helper rank,
    which writes nothing); returns the loss history [(step, loss, lr)]. resume: a checkpoint's
    payload to continue from. In a data-parallel group (plumbing.ranks), every rank draws the
    same global batch, takes its share and averages the gradients with the others."""
    rank, world = plumbing.rank_and_world()
    t0, seconds_before = time.perf_counter(), (resume or {}).get("train_s", 0.0)
    ema, opt = EMA(policy, tcfg.ema, resume), make_optimizer(policy, tcfg, device)
    sampler = torch.Generator().manual_seed(tcfg.seed * 1000)
    start, history = 0, []
    if resume is not None:
        opt.load_state_dict(resume["optimizer"])
        sampler.set_state(resume["sampler_state"])
        torch.set_rng_state(resume["torch_rng"])
        history = [(int(h[0]), *h[1:]) for h in resume["history"].tolist()]
        start = int(resume["step"])
        log(f"[train] resumed from step {start}")
    progress = Progress("train", tcfg.steps, tcfg.log_every)
    last_saved = start  # the step of the checkpoint on disk (0: none yet)
    policy.train()
    for step in range(start, tcfg.steps):
        lr = lr_at(step, tcfg)
        try:
            info = train_step(policy, opt, next_batch(data, tcfg, sampler, device, rank, world),
                              lr, tcfg)
        except TrainingFailed as e:
            kept = (f"the last good checkpoint (step {last_saved}) is kept in {out}"
                    if last_saved else "no checkpoint was written")
            raise TrainingFailed(f"step {step + 1}: {e}; stopped, {kept}. Lower --lr or check "
                                 f"the flags") from None
        ema.update(step)
        done = step + 1
        history.append((done, info["loss"], lr))
        if time.perf_counter() - progress.last >= tcfg.log_every or done == tcfg.steps:
            ms = 1e3 * (time.perf_counter() - progress.t0) / (done - start)  # since the (re)start
            progress(done - start, tcfg.steps - start, f"step {done}/{tcfg.steps} loss "
                     f"{np.mean([h[1] for h in history[-50:]]):.4f} lr {lr:.2e} {ms:.0f} ms/step"
                     + (f" ({world} processes)" if world > 1 else ""))
        if out and (done % tcfg.ckpt_every == 0 or done == tcfg.steps):
            save_checkpoint(policy, tcfg, opt, sampler, done, history, out,
                            seconds_before + time.perf_counter() - t0, ema)
            last_saved = done
    if tcfg.ema:
        ema.swap()  # the policy evaluated is the average
    return history


def save_checkpoint(policy, tcfg, opt, sampler, step, history, out, train_s=0.0, ema=None):
    """OUT/checkpoint.pt: the weights (with ema on, their average) and config (what --eval-only
    and LiraPolicy.load read), and the state --resume continues (the trained weights, optimizer,
    sampler and torch RNG, step, loss history, the seconds its steps took)."""
    trained = ({"trained_weights": [p.detach().clone() for p in ema.params]}
               if ema is not None and ema.decay else {})
    if trained:
        ema.swap()
    try:
        plumbing.save_atomic({**trained, "format": getattr(policy, "FORMAT", lira.CHECKPOINT_FORMAT),
                 "config": asdict(policy.cfg), "state_dict": policy.state_dict(),
                 "train_config": asdict(tcfg), "optimizer": opt.state_dict(), "step": step,
                 "sampler_state": sampler.get_state(), "torch_rng": torch.get_rng_state(),
                 "history": torch.tensor(history, dtype=torch.float64), "train_s": train_s},
                os.path.join(out, "checkpoint.pt"))
    finally:
        if trained:
            ema.swap()


def load_resume(path: str, cfg: LiraConfig, tcfg: TrainConfig, finished_ok: bool = False):
    """(policy, payload) of a run to continue; refused unless it holds a training state and was
    started with this model, the flags that decide its demos, and its --vlm. With finished_ok,
    a checkpoint of all tcfg.steps passes too (a study run cut off in its evaluation)."""
    policy, payload = lira.load_checkpoint(path, cfg)
    if not {"optimizer", "train_config", "sampler_state", "history", "step"} <= set(payload):
        raise ValueError(f"{path}: holds weights but no training state to resume from")
    done = int(payload["step"])
    if tcfg.steps < done or (tcfg.steps == done and not finished_ok):
        raise ValueError(f"--steps {tcfg.steps}: {path} has trained {done} steps "
                         f"already; give more to continue it")
    was = {"vlm": "scratch", **payload["train_config"]}  # the default of older runs
    was.setdefault("lira_queries", "frozen")
    was.setdefault("task", "pick-place")
    differ = [f"--{k.replace('_', '-')} {show(was[k])}" for k in ("seed", "task", "demos",
              "demo_noise", "vlm", "lira_queries") if getattr(tcfg, k) != was.get(k)]
    if differ:
        raise ValueError(f"{path} was trained with {' '.join(differ)}: resume it with those")
    return policy, payload


# --- The pretrained VLM stand-in (pretrain.py writes it) --------------------------------------

VLM_FORMAT = "lira-vlm-v3"  # v3: the instruction answered by its cube and the plate, 1 cm bins
# what the pretrained VLM decides; a policy that loads it must agree on each
VLM_FIELDS = ("image_size", "patch_size", "stem_channels", "keypoints", "film", "film_words",
              "max_words", "words_first", "width", "layers", "heads", "mlp_hidden", "queries")


def vlm_payload(tcfg: TrainConfig, cfg: LiraConfig) -> dict:
    """The pretrained VLM that --vlm cached reads (OUT/vlm.pt of pretrain.py), refused in one
    line if its config differs from cfg in a VLM_FIELDS field."""
    path = tcfg.vlm_checkpoint.replace("{layers}", str(cfg.layers))
    committed = {TrainConfig.vlm_checkpoint, *(d["vlm_checkpoint"] for d in TASK_DEFAULTS.values())}
    if tcfg.vlm_checkpoint in committed:  # a committed one, read from any folder
        path = os.path.join(plumbing.REPO, path)
    if not os.path.isfile(path):
        task = " --task two-step" * (tcfg.task == "two-step")
        raise FileNotFoundError(f"--vlm-checkpoint {path}: no such file; python pretrain.py"
                                f"{task} --layers {cfg.layers} writes one (then --vlm-checkpoint "
                                f"{pretrain_out(tcfg.task, cfg.layers)}/vlm.pt), or --vlm scratch "
                                f"trains the VLM anew")
    try:
        payload = lira.read_checkpoint(path, fmt=VLM_FORMAT)
    except ValueError as e:
        raise ValueError(f"--vlm-checkpoint {e}") from None
    fields_ = [k for k in VLM_FIELDS if k != "queries" or tcfg.lira_queries != "fresh"]
    was = {"film_words": "mean", **payload["config"]}  # the default of older checkpoints
    flag = lambda k, v: f" ({'--layers ' if k == 'layers' else f'--set {k}='}{v} fits it)" if (
        type(v) in (int, str)) else ""  # the flag that fits the policy to the checkpoint
    diff = [f"{k}: checkpoint {show(was.get(k))}, policy {show(getattr(cfg, k))}"
            + flag(k, was.get(k)) for k in fields_ if was.get(k) != getattr(cfg, k)]
    rows = payload["state_dict"].get("word_embed.weight", torch.empty(0)).shape[:1]
    if rows != (len(lira.VOCAB),):
        diff.append(f"vocabulary: checkpoint {tuple(rows)} words, lira.VOCAB {len(lira.VOCAB)}")
    if diff:
        raise ValueError(f"--vlm-checkpoint {path}: the pretrained VLM does not fit this model: "
                         + "; ".join(diff) + " (pretrain.py makes one that fits, or --vlm scratch"
                         + ("; --lira-queries fresh takes any M)" if "queries" in fields_ else ")"))
    return {**payload, "path": path}


def pretrain_out(task: str, layers: int) -> str:
    """pretrain.py's default --out for a task's VLM at L layers."""
    return f"runs/vlm-{'two-' * (task == 'two-step')}L{layers}"


def make_policy(cfg: LiraConfig, tcfg: TrainConfig, demos: dict) -> LiraPolicy:
    """A fresh policy to train (torch seeded with tcfg.seed): its VLM the pretrained one unless
    --vlm scratch, with the pretrained LIRA Queries unless --lira-queries fresh (then the new
    policy's own, N(0, 0.02)), normalised with the demos' statistics."""
    torch.manual_seed(tcfg.seed)
    policy = LiraPolicy(cfg)
    if tcfg.vlm != "scratch":
        payload = vlm_payload(tcfg, cfg)
        state = {k: v.float() for k, v in payload["state_dict"].items()}
        if tcfg.lira_queries == "fresh":
            state["query.tokens"] = policy.vlm.query.tokens.detach().clone()
        try:
            policy.vlm.load_state_dict(state)
        except RuntimeError as e:  # a key or a shape that differs
            raise ValueError(f"{payload['path']}: weights do not fit this TinyVLM "
                             f"({(str(e).strip().splitlines() or ['?'])[-1].strip()})") from None
    policy.set_normalization(demos["actions"], demos["proprio"])
    return adapt_vlm(policy, tcfg)


def adapt_vlm(policy: LiraPolicy, tcfg: TrainConfig) -> LiraPolicy:
    """What the action stage trains: the decoder and the proprio projector always; with --vlm
    scratch the whole VLM; with --vlm cached its LIRA Queries unless --lira-queries frozen (the
    paper trains them, and the VLM with LoRA, by the action loss), never its layers."""
    for p in policy.vlm.parameters():
        p.requires_grad = tcfg.vlm == "scratch"
    policy.vlm.query.tokens.requires_grad = tcfg.vlm == "scratch" or tcfg.lira_queries != "frozen"
    return policy


# --- 4. Closed-loop evaluation ----------------------------------------------------------------

def evaluate(policy, envs: list, seeds: list, tcfg: TrainConfig, device, options_for=None,
             record: bool = False, phase: str = "eval") -> dict:
    """sim.rollout with the policy's select_actions (a batched forward on every re-plan), and
    a Wilson interval. On rank 0 of a data-parallel group, nominal episodes (no options_for)
    are shared out: the progress lines count this process's share, the results all."""
    policy.eval()
    policy.n_action_steps = tcfg.n_action_steps
    rank, world = plumbing.rank_and_world()
    shared = options_for is None and rank == 0 and world > 1
    mine = plumbing.share_out(seeds) if shared else seeds
    progress = Progress(phase, len(mine), tcfg.log_every)
    out = sim.rollout(envs, mine, policy, options_for, record,
                      lambda done, k: progress(done, extra=f"success {k}/{done}"))
    if shared:  # every episode, in the order of seeds
        order = {s: k for k, s in enumerate(seeds)}
        episodes = sorted(out["episodes"] + plumbing.collect(), key=lambda e: order[e["seed"]])
        out = {**sim.summarise(episodes), "clips": out["clips"]}
    steps = [(k, n, sim.wilson(n, out["n_episodes"]))  # episodes with k steps done
             for k, n in enumerate(out["step_success"], 1)]
    return {**out, "ci95": sim.wilson(out["n_success"], out["n_episodes"]), "steps_ci95": steps}


def evaluate_and_report(policy, cfg, tcfg, opts: RunOptions, device, phases: dict) -> dict:
    """The nominal evaluation, opts.diagnose open during it; writes the gif."""
    envs = [sim.PickPlaceEnv(sim_config(cfg, tcfg, True))
            for _ in range(min(tcfg.eval_batch, tcfg.eval_episodes))]
    seeds = list(range(tcfg.eval_seed, tcfg.eval_seed + tcfg.eval_episodes))
    t0 = time.perf_counter()
    finish = opts.diagnose(policy, tcfg, device) if opts.diagnose else None
    out = evaluate(policy, envs, seeds, tcfg, device, record=True)
    phases["eval_s"] = time.perf_counter() - t0
    sim.write_gif(out.pop("clips"), os.path.join(tcfg.out, "rollout.gif"))
    fails = ", ".join(f"{st} {k}" for st, k in out["failures_by_stage"].items())
    log(f"[eval] failures by the furthest stage reached (and where the hand ended): {fails}")
    out.update(finish(envs, seeds) if finish else {})
    for env in envs:
        env.close()
    return {**out, "phases": phases}


def eval_folder(tcfg: TrainConfig, tag: str = "") -> str:
    """Where --eval-only writes: beside a training run's files, never over them, in a folder
    named by what decides the results (OUT/eval-seedS-nE, then each evaluation setting that
    differs from the default, then tag)."""
    base, name = TrainConfig.tiny(), f"eval-seed{tcfg.eval_seed}-n{tcfg.eval_episodes}"
    for f in fields(TrainConfig):
        v = getattr(tcfg, f.name)
        if f.metadata["group"] == "evaluation" and v != getattr(base, f.name) and f.name not in (
                "eval_seed", "eval_episodes", "eval_batch"):
            name += f"-{f.name.replace('_', '-')}{v}"
    return os.path.join(tcfg.out, name + tag)


def evaluate_checkpoint(tcfg: TrainConfig, opts: RunOptions, tag: str = "") -> dict:
    """--eval-only: the checkpoint's policy, with its own model, into eval_folder(tcfg, tag)."""
    policy, payload = lira.load_checkpoint(opts.eval_only)
    if tcfg.n_action_steps > policy.cfg.chunk:
        raise ValueError(f"--n-action-steps {tcfg.n_action_steps}: expected at most the "
                         f"checkpoint's chunk length H = {policy.cfg.chunk}")
    task = payload.get("train_config", {}).get("task", "pick-place")  # the task it learned
    tcfg = replace(tcfg, out=eval_folder(tcfg, tag), task=task)
    device = plumbing.pick_device(tcfg.device)
    m = {"routing": policy.cfg.routing, "radius": policy.cfg.radius,
         "checkpoint": opts.eval_only, "parameters": lira.count_parameters(policy),
         "versions": plumbing.versions(), "train_steps": int(payload.get("step", 0))}
    with plumbing.claim_folder(tcfg.out):
        m.update(evaluate_and_report(policy.to(device), policy.cfg, tcfg, opts, device, {}))
        plumbing.write_json(m, os.path.join(tcfg.out, "metrics.json"))
    log(f"[eval] results in {tcfg.out}")
    return m


# --- 5. The run: demos -> training -> evaluation, artifacts in --out --------------------------

@dataclass
class RunOptions:
    """What a run does besides its two configs: the mode flags, parsed once in main."""
    eval_only: str = ""  # a checkpoint to evaluate with its own model ("" = train one)
    resume: str | None = None  # None = a fresh run, "" = OUT/checkpoint.pt, else that checkpoint
    finished_ok: bool = False  # resume may find every step trained: then only evaluate (study)
    diagnose: object = None  # study.py's probe and suite: f(policy, tcfg, device) before the
    # nominal episodes returns g(envs, seeds), whose dict after them joins the results


def run_one(cfg: LiraConfig, tcfg: TrainConfig, opts: RunOptions) -> dict:
    """Demos -> training (continued with opts.resume) -> evaluation, artifacts in tcfg.out,
    which no other run may use meanwhile. Returns metrics."""
    with plumbing.claim_folder(tcfg.out):
        device, resume, t0 = plumbing.pick_device(tcfg.device), None, time.perf_counter()
        if opts.resume is not None:
            policy, resume = load_resume(opts.resume or os.path.join(tcfg.out, "checkpoint.pt"),
                                         cfg, tcfg, opts.finished_ok)
        demos = load_or_collect_demos(sim_config(cfg, tcfg), tcfg)
        phases = {"demos_s": time.perf_counter() - t0}
        log(f"[demos] {len(demos['lengths'])} successful episodes of {tcfg.demos}, "
            f"{int(demos['lengths'].sum())} frames, mean length {demos['lengths'].mean():.1f}, "
            f"cache {demos['cache']}, {phases['demos_s']:.1f}s")
        policy = (adapt_vlm(policy, tcfg) if resume else make_policy(cfg, tcfg, demos))
        policy.to(device)
        n_params = lira.count_parameters(policy)
        n_train = sum(p.numel() for p in policy.parameters() if p.requires_grad)
        log(f"[model] {type(policy).__name__} routing={cfg.routing} r={cfg.radius} "
            f"parameters {n_params:,} ({n_train:,} trained, --vlm {tcfg.vlm}"
            f"{'' if tcfg.vlm == 'scratch' else ', --lira-queries ' + tcfg.lira_queries}) "
            f"device {device}")
        t0, data = time.perf_counter(), ChunkDataset(demos, cfg)
        if tcfg.vlm == "cached":  # the feature cache: each frame once through the frozen VLM
            mb = data.cache_features(policy, device, queries=tcfg.lira_queries == "frozen")
            log(f"[features] {data.n} frames through the frozen VLM once, {mb:.0f} MB, "
                f"{time.perf_counter() - t0:.1f}s")
        world = plumbing.procs_for(tcfg, device)  # data-parallel: helpers train and evaluate
        with plumbing.ranks(world, train_helper, (cfg, policy.state_dict(), tcfg,
                            data.for_helpers(), resume), max(1, (tcfg.threads or os.cpu_count()
                                                                 or 1) // world)):
            history = train(policy, data, cfg, tcfg, device, tcfg.out, resume)
            # the training seconds of the steps kept, over every resume
            phases["train_s"] = (resume or {}).get("train_s", 0.0) + time.perf_counter() - t0
            metrics = {"routing": cfg.routing, "radius": cfg.radius, "vlm": tcfg.vlm,
                       "parameters": n_params, "trained_parameters": n_train,
                       "train_steps": tcfg.steps, "processes": world, "config": asdict(cfg),
                       "train_config": asdict(tcfg), "versions": plumbing.versions(),
                       "demo_cache": demos["cache"]}
            plumbing.write_loss_curve(history, tcfg.out)
            metrics.update(evaluate_and_report(policy, cfg, tcfg, opts, device, phases))
        plumbing.write_json(metrics, os.path.join(tcfg.out, "metrics.json"))
    return metrics


def summary(m: dict) -> str:
    (lo, hi), ph = m["ci95"], m["phases"]
    line = (f"{m['routing']:<11} r={m['radius'] if m['routing'] == 'lira' else '-'}  params "
            f"{m['parameters']:>9,}  steps {m['train_steps']:>6}  demos "
            f"{ph.get('demos_s', 0):6.1f}s  train {ph.get('train_s', 0):6.1f}s  eval "
            f"{ph.get('eval_s', 0):6.1f}s  success {m['n_success']}/{m['n_episodes']} = "
            f"{100 * m['success_rate']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]  mean length "
            f"{m['mean_length']:.1f}")
    if len(steps := m.get("steps_ci95", [])) > 1:  # two steps: each step's success
        line += "".join(f"  step {k} {n}/{m['n_episodes']} [{100 * a:.1f}, {100 * b:.1f}]"
                        for k, n, (a, b) in steps)
    return line


def run(cfg: LiraConfig, tcfg: TrainConfig, opts: RunOptions) -> int:
    """One run (--eval-only: one evaluation), then its summary line."""
    t0 = time.perf_counter()
    if tcfg.threads:
        torch.set_num_threads(tcfg.threads)
    m = evaluate_checkpoint(tcfg, opts) if opts.eval_only else run_one(cfg, tcfg, opts)
    log(f"\n===== summary (total {time.perf_counter() - t0:.0f}s) =====\n{summary(m)}")
    return 0


# --- 6. The command line: a flag per field a learner reaches for, --set for the rest ----------

MODE_FLAGS = {  # train.py's flags that are not config fields: they choose the mode
    "tiny": dict(action="store_true", help="the tiny preset, LiraConfig.tiny() and "
                 "TrainConfig.tiny(); it applies without the flag too"),
    "eval_only": dict(metavar="CHECKPOINT", help="evaluate CHECKPOINT with its own model, "
                      "without demos or training, into OUT/eval-... (OUT: the checkpoint's "
                      "folder unless --out; default: train)"),
    "resume": dict(nargs="?", const="", metavar="CHECKPOINT", help="continue training from "
                   "CHECKPOINT (default OUT/checkpoint.pt), given the flags that started it"),
}
# The fields a learner reaches for have a flag of their own, group by group; every other field
# of the configs is set with --set NAME=VALUE (docs/cli.md lists them all).
FLAGS = [("common", ("tiny", "task", "seed", "routing", "radius", "layers", "steps", "demos", "out",
                     "eval_only", "resume", "threads", "procs", "device")),
         ("model (LiraConfig)", ("queries", "bridge")),
         ("training (TrainConfig)", ("vlm", "vlm_checkpoint", "lira_queries", "batch_size", "lr",
                                     "demo_noise", "workers", "cache")),
         ("evaluation (TrainConfig)", ("eval_episodes", "eval_seed", "n_action_steps",
                                       "eval_steps"))]
EVAL_ONLY_READS = {f.name for f in fields(TrainConfig) if f.metadata["group"] == "evaluation"} | {
    "eval_only", "tiny", "out", "device", "threads", "log_every"}


def mode_rules(a) -> list:
    """train.py's table: [(a combination of flags, the flags it does not read, why)]."""
    return [(a.eval_only, set(vars(a)) - EVAL_ONLY_READS,
             "--eval-only takes the model and its training from the checkpoint"),
            (a.routing not in (None, "lira"), {"radius"}, "only --routing lira reads r (Eq. 1)"),
            (a.vlm == "scratch", {"lira_queries", "query_lr", "vlm_checkpoint"},
             "--vlm scratch trains a new VLM, its LIRA Queries with it"),
            (a.lira_queries in (None, "frozen"), {"query_lr"},
             "the LIRA Queries are frozen: --lira-queries tuned or fresh trains them")]


def build_parser() -> plumbing.Parser:
    p = plumbing.Parser(prog="train.py", description="\n\n".join(__doc__.split("\n\n")[:2]),
               formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False,
               usage="%(prog)s [-h] [--FLAG VALUE ...]")
    plumbing.add_flags(p, FLAGS, MODE_FLAGS, (LiraConfig.tiny(), TrainConfig.tiny()))
    return p


def parse(args):
    """(cfg, tcfg, opts) from the parsed flags, or ValueError (exit 2) naming the flag to change."""
    try:
        return parse_flags(args)
    except ValueError as e:
        raise plumbing.flag_error(e, args) from None


def parse_flags(args):
    plumbing.refuse_ignored(args, mode_rules(args))
    if args.eval_only and not os.path.isfile(args.eval_only):
        raise FileNotFoundError(f"--eval-only {args.eval_only}: no such checkpoint file")
    resume = args.resume or os.path.join(args.out or TrainConfig.out, "checkpoint.pt")
    if args.resume is not None and not os.path.isfile(resume):  # checked before any lock
        raise FileNotFoundError(f"--resume{' ' * bool(args.resume)}{args.resume}: no "
                                f"checkpoint {resume} to continue")
    cfg, tcfg = plumbing.configs_from_args(args, (LiraConfig.tiny(), TrainConfig.tiny()),
                                           TASK_DEFAULTS.get(args.task, {}))
    tcfg = replace(tcfg, out=default_out(args))
    opts = RunOptions(args.eval_only or "", args.resume)
    plumbing.check_machine(tcfg, cache=not opts.eval_only)
    if not opts.eval_only:  # an evaluation takes its model from the checkpoint
        check_run(cfg, tcfg)
    return cfg, tcfg, opts


def check_run(cfg: LiraConfig, tcfg: TrainConfig):
    """What a training run needs of the two configs together and of sim.py."""
    if tcfg.n_action_steps > cfg.chunk:
        raise ValueError(f"n_action_steps={tcfg.n_action_steps}: expected at most the chunk "
                         f"length H = {cfg.chunk}")
    if cfg.max_words < sim.MAX_INSTRUCTION_WORDS:
        raise ValueError(f"max_words={cfg.max_words}: expected at least "
                         f"{sim.MAX_INSTRUCTION_WORDS} (sim's longest instruction)")
    if tcfg.vlm != "scratch":
        vlm_payload(tcfg, cfg)  # refused now, before any demo, if it does not fit
    if (cfg.action_dim, cfg.proprio_dim) != (sim.ACTION_DIM, sim.PROPRIO_DIM):
        raise ValueError(f"action_dim={cfg.action_dim}, proprio_dim={cfg.proprio_dim}: "
                         f"sim.py needs {sim.ACTION_DIM} and {sim.PROPRIO_DIM}")


def default_out(args) -> str:
    """--out, else the checkpoint's folder for --eval-only, else TrainConfig's runs/tiny."""
    if args.out:
        return args.out
    return os.path.dirname(os.path.abspath(args.eval_only)) if args.eval_only else TrainConfig.out


def main(argv=None) -> int:
    plumbing.code_commit()  # the code this run is made of, before anything can change it
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help (0), or a flag argparse refused (2, said in one line)
        return e.code
    return plumbing.exit_code("train.py", lambda: run(*parse(args)),
                     lambda: plumbing.interrupted_state(default_out(args), bool(args.eval_only)))


if __name__ == "__main__":
    sys.exit(main())
