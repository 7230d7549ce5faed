"""train.py: scripted demos -> a trained LIRA policy -> its closed-loop success rate, in one run.

    python train.py --tiny                      # demos, training, evaluation (a laptop CPU)
    python train.py --tiny --compare            # one-to-one (VLA-Adapter) vs LIRA, same demos/seeds
    python train.py --eval-only runs/tiny/checkpoint.pt --perturb all --levels 1 3 5
    torchrun --nproc_per_node 2 train.py --tiny # DistributedDataParallel (gloo on CPU, nccl on GPU)

Phases (each prints a progress line every few seconds):
 1. demos: sim.collect_demos on seeds seed*100000 + j, cached under .cache/demos by a key of
    everything that determines them (including the source of sim.py, so a stale cache is
    never used);
 2. training: AdamW, linear warm-up then cosine decay, Eq. 3 on normalised action chunks;
    a quarter of each batch comes from the episodes' openings, where only the instruction names
    the cube (key frames, ChunkDataset.sample);
 3. evaluation: closed loop on seeds eval_seed.. (disjoint from every training seed): predict
    H = chunk actions, execute the first n_action_steps, re-plan. Success with a Wilson 95% CI,
    the furthest stage each failure reached, the attention probe and the grounding probe (where
    the aux head puts the named cube on each episode's first frame).
Artifacts in --out: checkpoint.pt (weights, both configs, normalisation statistics, optimizer,
step and RNG state), metrics.json, loss.csv, loss.png, rollout.gif.

Flags come from the LiraConfig (model) and TrainConfig (training) dataclass fields.
Diagnostics of the learning problem ("the ladder"): --obs privileged replaces the images by the
true cube and plate positions (an MLP, same objective and chunk execution); --target red
fixes the named cube (vision without language).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import hashlib
import json
import math
import os
import platform
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
import torch
import torch.nn as nn

import lira
import sim
from lira import LiraConfig, LiraPolicy


MAX_SEED = (2**31 - 1) // 100_000 - 1  # the largest --seed whose demo seeds fit in int32


@dataclass
class TrainConfig:
    # --- seeds and data ---------------------------------------------------------------------
    seed: int = 0  # seeds torch, the batch sampler and the demo seeds (seed*100000 + j)
    demos: int = 500  # scripted-expert episodes
    demo_noise: float = 0.3  # std of noise on executed actions (labels stay clean): DART
    workers: int = 2  # processes collecting demos
    cache: str = ".cache/demos"  # demo cache directory
    # --- optimisation -------------------------------------------------------------------
    steps: int = 3500
    batch_size: int = 32
    lr: float = 2e-3
    weight_decay: float = 0.01
    warmup: int = 200  # linear warm-up steps, then cosine decay to lr/10
    grad_clip: float = 1.0
    ema: float = 0.0  # decay of a weight average to save and evaluate instead (0 = off)
    augment: int = 0  # random shift of each training image by up to this many pixels (0 = off)
    key_share: float = 0.25  # share of each batch drawn from key frames (ChunkDataset.sample)
    key_frames: int = 4  # frames per decision: an episode's first ones, those before a grip change
    key_events: str = "start"  # key frames: "start" (openings only) or "both" (and grip changes)
    ckpt_every: int = 500  # steps between checkpoints (and at the end)
    # --- evaluation ---------------------------------------------------------------------
    eval_episodes: int = 100
    eval_seed: int = 10_000_000  # first evaluation seed; never a training seed
    n_action_steps: int = 4  # actions executed from each predicted chunk before re-planning
    eval_batch: int = 25  # environments stepped in lockstep (one batched forward)
    suite_episodes: int = 0  # episodes per perturbation cell and for grounding (0 = eval_episodes)
    eval_steps: int = 0  # step limit of an evaluation episode (0 = sim.SimConfig.max_steps)
    # --- diagnostics (the ladder) ---------------------------------------------------------
    obs: str = "pixels"  # "pixels" (LIRA) or "privileged" (true positions, an MLP)
    target: str = ""  # "" = language picks the cube; a colour fixes it (no language needed)
    # --- run ------------------------------------------------------------------------------
    device: str = "auto"  # auto: cuda, then mps, then cpu
    out: str = "runs/tiny"
    threads: int = 0  # torch threads (0 = torch's default)
    log_every: float = 5.0  # seconds between progress lines

    def __post_init__(self):
        for name in ("seed", "demos", "workers", "steps", "batch_size", "warmup", "ckpt_every",
                     "eval_episodes", "eval_seed", "n_action_steps", "eval_batch", "threads",
                     "suite_episodes", "eval_steps", "augment", "key_frames"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"{name}={v!r}: expected an integer")
        for name in ("demo_noise", "lr", "weight_decay", "grad_clip", "ema", "log_every",
                     "key_share"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{name}={v!r}: expected a finite number")
        if self.obs not in ("pixels", "privileged"):
            raise ValueError(f"obs={self.obs!r}: expected 'pixels' or 'privileged'")
        if self.target and self.target not in sim.COLORS:
            raise ValueError(f"target={self.target!r}: expected '' or one of {sim.COLORS}")
        for name in ("demos", "steps", "batch_size", "eval_batch", "n_action_steps", "ckpt_every",
                     "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}: expected a positive integer")
        for name in ("workers", "warmup", "threads", "suite_episodes", "eval_steps", "augment"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)}: expected an integer >= 0")
        for name in ("demo_noise", "weight_decay", "grad_clip"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)}: expected a number >= 0 (0 = off)")
        if self.lr <= 0 or self.log_every <= 0:
            raise ValueError(f"lr={self.lr}, log_every={self.log_every}: expected numbers > 0")
        if not 0 <= self.key_share <= 1:
            raise ValueError(f"key_share={self.key_share}: expected a share in [0, 1] (0 = "
                             f"uniform over all frames)")
        if self.key_frames < 1:
            raise ValueError(f"key_frames={self.key_frames}: expected a positive integer")
        if self.key_events not in ("start", "both"):
            raise ValueError(f"key_events={self.key_events!r}: expected 'start' (episode openings) "
                             f"or 'both' (and the frames before each gripper change)")
        if not 0 <= self.ema < 1:
            raise ValueError(f"ema={self.ema}: expected a decay in [0, 1) (0 = no averaging)")
        if self.demos > 100_000:
            raise ValueError(f"demos={self.demos}: expected at most 100000 (seed*100000 + j)")
        # every seed is a numpy / MuJoCo seed and a JSON number: keep them in int32
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"seed={self.seed}: expected 0 <= seed <= {MAX_SEED} (demo seeds "
                             f"seed*100000 + j must fit in 32 bits)")
        if not 0 <= self.eval_seed <= 2**31 - 1 - self.eval_episodes:
            raise ValueError(f"eval_seed={self.eval_seed}: expected 0 <= eval_seed <= "
                             f"{2**31 - 1 - self.eval_episodes}")
        train = range(self.seed * 100_000, self.seed * 100_000 + self.demos)
        evals = range(self.eval_seed, self.eval_seed + self.eval_episodes)
        if max(train.start, evals.start) < min(train.stop, evals.stop):
            raise ValueError(f"evaluation seeds {evals.start}..{evals.stop - 1} overlap the "
                             f"training seeds {train.start}..{train.stop - 1}: change --eval-seed")

    @classmethod
    def tiny(cls, **overrides):
        return cls(**overrides)

    @property
    def demo_seeds(self):
        return range(self.seed * 100_000, self.seed * 100_000 + self.demos)


def log(msg: str):
    if int(os.environ.get("RANK", "0")) == 0:
        print(msg, flush=True)


class Progress:
    """Prints 'phase k/n ... ETA' at most every `every` seconds (and at the end)."""

    def __init__(self, phase: str, total: int, every: float):
        self.phase, self.total, self.every = phase, total, every
        self.t0 = self.last = time.perf_counter()

    def __call__(self, done: int, total: int = None, extra: str = ""):
        total = total or self.total
        now = time.perf_counter()
        if now - self.last < self.every and done < total:
            return
        self.last = now
        rate = done / max(now - self.t0, 1e-9)
        eta = (total - done) / rate if rate > 0 else float("nan")
        log(f"[{self.phase}] {done}/{total} {extra} elapsed {now - self.t0:.0f}s ETA {eta:.0f}s")


# ---------------------------------------------------------------------------------------------
# 1. Demos
# ---------------------------------------------------------------------------------------------

DEMO_KEYS = ("agentview", "wrist", "proprio", "actions", "privileged", "cubes")


def demo_cache_path(sim_cfg: sim.SimConfig, tcfg: TrainConfig) -> str:
    """A cache file named by a hash of everything that determines the demos."""
    with open(sim.__file__, "rb") as f:
        source = hashlib.sha256(f.read()).hexdigest()
    key = json.dumps({"sim": asdict(sim_cfg), "seeds": [tcfg.demo_seeds.start, tcfg.demos],
                      "noise": tcfg.demo_noise, "target": tcfg.target, "source": source},
                     sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return os.path.join(tcfg.cache, f"demos-{digest}.npz")


def load_or_collect_demos(sim_cfg: sim.SimConfig, tcfg: TrainConfig, rank: int = 0) -> dict:
    """Episodes flattened into arrays, plus 'starts'/'lengths'/'instructions'."""
    path = demo_cache_path(sim_cfg, tcfg)
    lock = None
    if rank == 0 and not os.path.exists(path):
        lock = claim_collection(path)
    if lock is not None:
        try:
            collect_into_cache(sim_cfg, tcfg, path)
        finally:
            os.remove(lock)
    if torch.distributed.is_initialized():
        torch.distributed.barrier()
    try:
        demos = read_demo_cache(path)
    except DamagedCache as e:
        if rank != 0 or torch.distributed.is_initialized():
            raise ValueError(f"{e}; delete it and run again") from None
        log(f"[demos] {e}: deleting it and collecting the demos again")
        os.remove(path)
        return load_or_collect_demos(sim_cfg, tcfg, rank)
    demos = successful_only(demos)
    demos["cache"] = path
    return demos


class DamagedCache(ValueError):
    pass


def read_demo_cache(path: str) -> dict:
    """The arrays of a demo cache, or DamagedCache naming the file (truncated, not a zip,
    missing arrays, or arrays of inconsistent lengths)."""
    need = set(DEMO_KEYS) | {"lengths", "success", "instructions", "seeds"}
    try:
        with np.load(path) as data:
            missing = need - set(data.files)
            if missing:
                raise DamagedCache(f"demo cache {path} is damaged (missing {sorted(missing)})")
            demos = {k: data[k] for k in data.files}
    except DamagedCache:
        raise
    except Exception as e:  # BadZipFile, EOFError, ValueError, OSError, zlib.error, ...
        raise DamagedCache(f"demo cache {path} is damaged ({type(e).__name__}: "
                           f"{str(e).splitlines()[0] if str(e) else 'unreadable'})") from None
    frames = int(demos["lengths"].sum())
    if any(len(demos[k]) != frames for k in DEMO_KEYS) or len(demos["success"]) != len(demos["lengths"]):
        raise DamagedCache(f"demo cache {path} is damaged (array lengths disagree)")
    return demos


def try_lock(lock: str):
    """Create `lock` holding our pid. Returns None if we hold it now, else the pid of the live
    process that does. A lock whose process is gone is taken over."""
    while True:
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                with open(lock) as f:
                    pid = int(f.read() or 0)
                os.kill(pid, 0)  # raises if that process is gone
            except (ProcessLookupError, ValueError, FileNotFoundError):
                try:
                    os.remove(lock)  # stale: its holder died
                except FileNotFoundError:
                    pass
                continue
            except PermissionError:
                pass  # alive, another user's
            return pid
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        return None


def claim_collection(path: str):
    """A lock file (path.lock holding our pid) so that runs side by side collect the same demos
    once: returns the lock when this process should collect, or None once another process has
    written the cache. A lock whose process is gone is taken over."""
    lock = path + ".lock"
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    said = False
    while not os.path.exists(path):
        pid = try_lock(lock)
        if pid is not None:
            if not said:
                log(f"[demos] process {pid} is collecting these demos ({path}); waiting for it")
                said = True
            time.sleep(2.0)
            continue
        if os.path.exists(path):  # finished between our check and the claim
            os.remove(lock)
            return None
        return lock
    return None


def collect_into_cache(sim_cfg: sim.SimConfig, tcfg: TrainConfig, path: str):
    progress = Progress("demos", tcfg.demos, tcfg.log_every)
    options = {"target": tcfg.target} if tcfg.target else None
    episodes = sim.collect_demos(tcfg.demos, tcfg.demo_seeds.start, cfg=sim_cfg,
                                 noise=tcfg.demo_noise, workers=tcfg.workers,
                                 progress=progress, options=options)
    flat = {k: np.concatenate([e[k] for e in episodes]) for k in DEMO_KEYS}
    flat["lengths"] = np.array([len(e["actions"]) for e in episodes])
    flat["success"] = np.array([e["success"] for e in episodes])
    flat["instructions"] = np.array([e["instruction"] for e in episodes])
    flat["seeds"] = np.array([e["seed"] for e in episodes])
    tmp = path + f".{os.getpid()}.tmp.npz"
    try:
        np.savez(tmp, **flat)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def successful_only(demos: dict) -> dict:
    """Drop the (rare) episodes the noisy expert failed: they would teach the failure."""
    ok = demos["success"].astype(bool)
    if ok.all():
        return demos
    frame_ok = np.repeat(ok, demos["lengths"])
    out = {k: demos[k][frame_ok] for k in DEMO_KEYS}
    out.update({k: demos[k][ok] for k in ("lengths", "success", "instructions", "seeds")})
    return out


class ChunkDataset:
    """Frames of all episodes; a sample is a frame plus the H actions from it (padded by
    repeating the episode's last action past its end)."""

    def __init__(self, demos: dict, cfg: LiraConfig):
        self.d = demos
        lengths = demos["lengths"]
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        ends = np.repeat(starts + lengths, lengths)  # (frames,) end of each frame's episode
        frame = np.arange(lengths.sum())
        self.chunk_idx = np.minimum(frame[:, None] + np.arange(cfg.chunk), ends[:, None] - 1)
        self.episode = np.repeat(np.arange(len(lengths)), lengths)  # (frames,)
        self.starts, self.lengths = starts, lengths  # (episodes,) each
        self._key_index = {}  # key_frames -> key_frame_index(key_frames)
        self.words = lira.tokenize([str(s) for s in demos["instructions"]], cfg.max_words)
        self.n = int(lengths.sum())
        self.aux, self.scene = aux_targets(demos)  # (frames, 12), (frames, 24)

    def key_frame_index(self, k: int) -> np.ndarray:
        """The key frames (sorted frame indices): where the expert takes a decision that the
        frames after it give away. In each episode, its first k frames (which cube: only the
        words tell, since the hand then heads for that cube) and the k frames up to each change
        of the gripper label (when to close and when to open: rare frames, one event each)."""
        grip = np.sign(self.d["actions"][:, -1])  # (frames,) the gripper label's sign
        change = np.flatnonzero(grip[1:] != grip[:-1]) + 1  # first frame of each new label
        change = change[self.starts[self.episode[change]] != change]  # not across episodes
        first = self.starts[self.episode[change]]  # (changes,) clipped at the episode's start
        last = self.starts + self.lengths - 1  # (episodes,)
        openings = np.minimum(self.starts[:, None] + np.arange(k), last[:, None])  # (episodes, k)
        before = np.maximum(change[:, None] - np.arange(k), first[:, None])  # (changes, k)
        return np.unique(np.concatenate([openings.ravel(), before.ravel()]))

    def sample(self, tcfg: TrainConfig, generator: torch.Generator) -> np.ndarray:
        """Frame indices of one training batch (B,), drawn from `generator`: uniform over all
        frames, except that a share tcfg.key_share of the batch is drawn uniformly from the key
        frames (key_frame_index; our choice, not in the paper); with tcfg.key_events = "start",
        from the openings only (an episode, then one of its first key_frames frames: what commit
        3bb8cfd's --start-share drew). Why: uniform sampling gives the
        frames where the instruction decides the target ~4/43 of a batch, and a policy can fit
        the rest without reading the words (the hand's path gives the cube away); it then
        picks a cube at chance. The release is as rare (README, Results)."""
        idx = torch.randint(self.n, (tcfg.batch_size,), generator=generator).numpy()
        n_key = int(round(tcfg.key_share * tcfg.batch_size))
        if n_key and tcfg.key_events == "start":
            ep = torch.randint(len(self.starts), (n_key,), generator=generator).numpy()
            offset = torch.randint(tcfg.key_frames, (n_key,), generator=generator).numpy()
            idx[:n_key] = self.starts[ep] + np.minimum(offset, self.lengths[ep] - 1)
        elif n_key:
            if tcfg.key_frames not in self._key_index:  # computed once per k
                self._key_index[tcfg.key_frames] = self.key_frame_index(tcfg.key_frames)
            key = self._key_index[tcfg.key_frames]
            idx[:n_key] = key[torch.randint(len(key), (n_key,), generator=generator).numpy()]
        return idx  # (B,)

    def batch(self, idx: np.ndarray) -> dict:
        d = self.d
        return {
            "agentview": torch.from_numpy(d["agentview"][idx]),  # (B, S, S, 3) uint8
            "wrist": torch.from_numpy(d["wrist"][idx]),
            "words": self.words[self.episode[idx]],  # (B, max_words)
            "proprio": torch.from_numpy(d["proprio"][idx]),  # (B, P)
            "actions": torch.from_numpy(d["actions"][self.chunk_idx[idx]]),  # (B, H, A)
            "privileged": torch.from_numpy(d["privileged"][idx]),  # (B, 6)
            "aux_target": torch.from_numpy(self.aux[idx]),  # (B, 12)
            "scene_target": torch.from_numpy(self.scene[idx]),  # (B, 24)
        }


def random_shift(batch: dict, pad: int, generator: torch.Generator) -> dict:
    """Image augmentation (DrQ's random shift; not in the paper): pad each camera image by
    `pad` pixels (edge replicated) and crop it back at an offset drawn per sample and camera
    from `generator`, so a resumed run draws the same shifts. Other keys pass through."""
    out = dict(batch)
    for cam in ("agentview", "wrist"):
        img = batch[cam]  # (B, S, S, 3) uint8
        B, S = img.shape[0], img.shape[1]
        padded = nn.functional.pad(img.permute(0, 3, 1, 2).float(), (pad,) * 4, mode="replicate")
        padded = padded.permute(0, 2, 3, 1).to(img.dtype)  # (B, S+2p, S+2p, 3)
        dy, dx = torch.randint(2 * pad + 1, (2, B, 1), generator=generator)  # (B, 1) each
        rows = dy + torch.arange(S)  # (B, S)
        cols = dx + torch.arange(S)  # (B, S)
        out[cam] = padded[torch.arange(B)[:, None, None], rows[:, :, None], cols[:, None, :]]
    return out


def aux_targets(demos: dict):
    """What the auxiliary heads regress (training only), in metres.
    From the LIRA Queries (12): the named cube and the plate, absolute and relative to the hand.
    From the keypoints of both cameras (24): the red, green, blue cubes and the plate, absolute
    (what agentview sees) and relative to the hand (what the wrist camera sees)."""
    ee = demos["proprio"][:, None, :3]  # (frames, 1, 3)
    named = demos["privileged"].reshape(-1, 2, 3)  # (frames, 2, 3): target cube, plate
    scene = np.concatenate([demos["cubes"].reshape(-1, 3, 3), named[:, 1:]], 1)  # (frames, 4, 3)
    aux = np.concatenate([named, named - ee], 1).reshape(len(ee), -1)  # (frames, 12)
    scene = np.concatenate([scene, scene - ee], 1).reshape(len(ee), -1)  # (frames, 24)
    return aux.astype(np.float32), scene.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# The ladder's first rung: a policy on privileged state (no images)
# ---------------------------------------------------------------------------------------------

class PrivilegedPolicy(nn.Module):
    """MLP on [true target cube and plate positions; proprio] -> (B, H, A), same Eq. 3 loss.
    A diagnostic: if it fails, the action interface or the evaluation loop is broken."""

    def __init__(self, cfg: LiraConfig, hidden: int = 256):
        super().__init__()
        self.cfg = cfg
        self.net = nn.Sequential(nn.Linear(6 + cfg.proprio_dim, hidden), nn.GELU(),
                                 nn.Linear(hidden, hidden), nn.GELU(),
                                 nn.Linear(hidden, cfg.chunk * cfg.action_dim))
        for name, dim in (("action", cfg.action_dim), ("proprio", cfg.proprio_dim), ("aux", 6)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))

    def set_normalization(self, actions, proprio, aux_target, scene_target=None):
        LiraPolicy.set_normalization(self, actions, proprio, None)
        x = torch.as_tensor(aux_target[:, :6], dtype=torch.float32)  # target cube, plate
        self.aux_mean[:], self.aux_std[:] = x.mean(0), x.std(0).clamp(min=1e-2)

    def _chunk(self, batch):
        x = torch.cat([(batch["privileged"] - self.aux_mean) / self.aux_std,
                       (batch["proprio"] - self.proprio_mean) / self.proprio_std], dim=-1)
        return self.net(x).view(-1, self.cfg.chunk, self.cfg.action_dim)  # (B, H, A)

    def forward(self, batch):
        target = (batch["actions"] - self.action_mean) / self.action_std
        loss = lira.l1_chunk_loss(self._chunk(batch), target)
        return loss, {"loss": loss.item(), "action_l1": loss.item()}

    @torch.no_grad()
    def predict_chunk(self, obs):
        return self._chunk(obs) * self.action_std + self.action_mean


def build_policy(cfg: LiraConfig, tcfg: TrainConfig):
    return PrivilegedPolicy(cfg) if tcfg.obs == "privileged" else LiraPolicy(cfg)


def load_policy(path: str, cfg: LiraConfig = None):
    """(policy, payload) from a checkpoint of either policy class."""
    payload = lira.read_checkpoint(path)
    if payload.get("policy") == "privileged":
        saved = LiraConfig(**payload["config"])
        policy = PrivilegedPolicy(saved)
        policy.load_state_dict(payload["state_dict"], strict=True)
        return policy, payload
    return LiraPolicy.load(path, cfg)


# ---------------------------------------------------------------------------------------------
# 2. Training
# ---------------------------------------------------------------------------------------------

def lr_at(step: int, tcfg: TrainConfig) -> float:
    """Linear warm-up, then cosine decay from lr to lr/10."""
    if step < tcfg.warmup:
        return tcfg.lr * (step + 1) / tcfg.warmup
    frac = (step - tcfg.warmup) / max(1, tcfg.steps - tcfg.warmup)
    return tcfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))


def to_device(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v
            for k, v in batch.items()}


def train(policy, data: ChunkDataset, cfg: LiraConfig, tcfg: TrainConfig, device, out: str,
          resume: dict = None, rank: int = 0, world: int = 1):
    """Trains in place; returns the loss history [(step, loss, action_l1, aux_l1, lr)]."""
    model = policy
    if world > 1:
        model = nn.parallel.DistributedDataParallel(policy)
    decay = [p for n, p in policy.named_parameters() if p.dim() >= 2]
    no_decay = [p for n, p in policy.named_parameters() if p.dim() < 2]
    fused = device.type in ("cpu", "cuda")  # one kernel for all parameters (same results to 1e-5)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": tcfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=tcfg.lr, fused=fused)
    ema = WeightAverage(policy, tcfg.ema)
    sampler = torch.Generator().manual_seed(tcfg.seed * 1000 + rank)
    start, history = 0, []
    if resume is not None:
        policy.load_state_dict(resume["train_state_dict"])
        ema.load_state_dict(resume["state_dict"])
        ema.updates = int(resume["ema_updates"])
        opt.load_state_dict(resume["optimizer"])
        sampler.set_state(resume["sampler_state"][rank] if world > 1 else resume["sampler_state"][0])
        torch.set_rng_state(resume["torch_rng"])
        history = [(int(h[0]), *h[1:]) for h in resume["history"].tolist()]
        start = int(resume["step"])
        log(f"[train] resumed from step {start}")
    progress = Progress("train", tcfg.steps, tcfg.log_every)
    t_last, s_last = time.perf_counter(), start
    last_saved = start  # the step of the checkpoint on disk (0: none yet)
    policy.train()
    for step in range(start, tcfg.steps):
        lr = lr_at(step, tcfg)
        for group in opt.param_groups:
            group["lr"] = lr
        idx = data.sample(tcfg, sampler)  # (B,)
        batch = data.batch(idx)
        if tcfg.augment:
            batch = random_shift(batch, tcfg.augment, sampler)
        loss, info = model(to_device(batch, device))
        if not math.isfinite(info["loss"]):
            kept = (f"the last good checkpoint (step {last_saved}) is kept in {out}"
                    if last_saved else "no checkpoint was written")
            raise TrainingFailed(f"step {step + 1}: the loss is {info['loss']} (action L1 "
                                 f"{info['action_l1']}, aux L1 {info.get('aux_l1', '-')}); "
                                 f"stopped, {kept}. Lower --lr or check the flags")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if tcfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(policy.parameters(), tcfg.grad_clip)
        opt.step()
        ema.update(policy)
        history.append((step + 1, info["loss"], info["action_l1"], info.get("aux_l1", float("nan")),
                        lr))
        done = step + 1
        if time.perf_counter() - progress.last >= tcfg.log_every or done == tcfg.steps:
            now = time.perf_counter()
            ms = (now - t_last) / max(1, done - s_last) * 1e3
            t_last, s_last = now, done
            recent = np.mean([h[1] for h in history[-50:]])
            progress(done - start, tcfg.steps - start,
                     f"step {done}/{tcfg.steps} loss {recent:.4f} lr {lr:.2e} {ms:.0f} ms/step")
        if done % tcfg.ckpt_every == 0 or done == tcfg.steps:
            states = [sampler.get_state()]
            if world > 1:  # every rank's sampler, so that a resumed torchrun continues each stream
                states = [None] * world
                torch.distributed.all_gather_object(states, sampler.get_state())
            if rank == 0:
                save_checkpoint(policy, ema, tcfg, opt, states, done, history, out)
            last_saved = done
    ema.copy_to(policy)  # what is evaluated (and saved as "state_dict") is the average
    return history


class WeightAverage:
    """An exponential moving average of the parameters (buffers are copied as they are).

    Success that arrives late in a cosine schedule is the classic sign of a noisy last iterate;
    the average is what train.py saves as the policy's weights and evaluates. The effective
    decay ramps up as min(decay, (1 + n) / (10 + n)) after n updates, so that the early average
    forgets the initialisation; decay 0 keeps the last iterate."""

    def __init__(self, policy: nn.Module, decay: float):
        self.decay, self.updates = decay, 0
        self.names = [n for n, _ in policy.named_parameters()]
        self.avg = [p.detach().clone() for p in policy.parameters()]

    @torch.no_grad()
    def update(self, policy: nn.Module):
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        torch._foreach_lerp_(self.avg, [p.detach() for p in policy.parameters()], 1.0 - d)

    def state_dict(self, policy: nn.Module) -> dict:
        """The policy's state_dict with the averaged parameters in place of its own."""
        state = dict(policy.state_dict())
        state.update({n: a.clone() for n, a in zip(self.names, self.avg)})
        return state

    def load_state_dict(self, state: dict):
        for n, a in zip(self.names, self.avg):
            a.copy_(state[n])

    @torch.no_grad()
    def copy_to(self, policy: nn.Module):
        for p, a in zip(policy.parameters(), self.avg):
            p.copy_(a)


def save_checkpoint(policy, ema, tcfg, opt, states, step, history, out):
    """"state_dict" holds the averaged weights (what --eval-only loads); "train_state_dict" the
    last iterate, which --resume continues."""
    lira.save_atomic({"format": lira.CHECKPOINT_FORMAT, "config": asdict(policy.cfg),
                      **({"policy": "privileged"} if isinstance(policy, PrivilegedPolicy) else {}),
                      "state_dict": ema.state_dict(policy), "train_state_dict": policy.state_dict(),
                      "ema_updates": ema.updates, "train_config": asdict(tcfg),
                      "optimizer": opt.state_dict(), "step": step, "sampler_state": states,
                      "torch_rng": torch.get_rng_state(),
                      "history": torch.tensor(history, dtype=torch.float64)},
                     os.path.join(out, "checkpoint.pt"))


# ---------------------------------------------------------------------------------------------
# 3. Closed-loop evaluation
# ---------------------------------------------------------------------------------------------

def wilson(k: int, n: int, z: float = 1.96):
    """Wilson score 95% interval for k successes in n trials."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def obs_batch(observations: list, infos: list, device) -> dict:
    return {
        "agentview": torch.from_numpy(np.stack([o["agentview"] for o in observations])).to(device),
        "wrist": torch.from_numpy(np.stack([o["wrist"] for o in observations])).to(device),
        "proprio": torch.from_numpy(np.stack([o["proprio"] for o in observations])).to(device),
        "instruction": [o["instruction"] for o in observations],
        "privileged": torch.from_numpy(np.stack([i["privileged"] for i in infos])).to(device),
    }


def evaluate(policy, envs: list, seeds: list, tcfg: TrainConfig, device, options_for=None,
             record: bool = False, phase: str = "eval") -> dict:
    """Roll out one episode per seed, len(envs) at a time in lockstep, re-planning every
    n_action_steps with one batched forward. options_for(seed, env) -> reset options or None.
    Returns per-episode results and totals; with record, frames of a success and a failure."""
    policy.eval()
    results, clips = [], {}
    progress = Progress(phase, len(seeds), tcfg.log_every)
    for w0 in range(0, len(seeds), len(envs)):
        wave = seeds[w0:w0 + len(envs)]
        obs, infos, queues, frames, done = [], [], [], [], []
        for env, seed in zip(envs, wave):
            o, info = env.reset(seed=int(seed), options=options_for(seed, env) if options_for else None)
            obs.append(o), infos.append(info), queues.append([]), frames.append([]), done.append(None)
        steps, best, nearest = [0] * len(wave), [0] * len(wave), [None] * len(wave)
        while any(d is None for d in done):
            live = [j for j, d in enumerate(done) if d is None]
            need = [j for j in live if not queues[j]]
            if need:
                chunk = policy.predict_chunk(obs_batch([obs[j] for j in need],
                                                       [infos[j] for j in need], device))
                chunk = chunk[:, :tcfg.n_action_steps].cpu().numpy()
                for j, actions in zip(need, chunk):
                    queues[j] = list(actions)
            for j in live:
                if record:
                    frames[j].append(np.concatenate([obs[j]["agentview"], obs[j]["wrist"]], 1))
                obs[j], _, terminated, truncated, infos[j] = envs[j].step(queues[j].pop(0))
                steps[j] += 1
                best[j] = max(best[j], sim.STAGES.index(infos[j]["stage"]))
                if terminated or truncated:
                    done[j] = bool(infos[j]["is_success"])
                    cubes, hand = envs[j].cube_positions(), envs[j].ee_pos()
                    nearest[j] = min(cubes, key=lambda c: np.linalg.norm(cubes[c] - hand))
        for j, seed in enumerate(wave):
            results.append({"seed": int(seed), "success": done[j], "steps": steps[j],
                            "instruction": obs[j]["instruction"], "target": infos[j]["target"],
                            "best_stage": sim.STAGES[best[j]], "final_stage": infos[j]["stage"],
                            "nearest_cube_at_end": nearest[j]})
            key = "success" if done[j] else "failure"
            if record and key not in clips:
                clips[key] = (frames[j], obs[j]["instruction"])
        progress(len(results), extra=f"success {sum(r['success'] for r in results)}/{len(results)}")
    k, n = sum(r["success"] for r in results), len(results)
    failed = [r for r in results if not r["success"]]
    stages = {st: sum(r["best_stage"] == st for r in failed) for st in sim.STAGES[:-1]}
    stages["hand_at_another_cube"] = sum(r["nearest_cube_at_end"] != r["target"] for r in failed)
    return {"success_rate": k / max(n, 1), "n_episodes": n, "n_success": k, "ci95": wilson(k, n),
            "mean_length": float(np.mean([r["steps"] for r in results])) if results else 0.0,
            "failures_by_stage": stages, "episodes": results, "clips": clips}


class AttentionProbe:
    """The attention-mass diagnostic: while open, every Bridge Attention forward adds its
    routed-branch weights (summed over batch, heads and Action Queries) to a running total;
    close() returns, per PFB i, lira.attention_mass of the mean: the share of the branch that
    falls on each source layer and on E^p, with tanh(g), over `frames` observations."""

    def __init__(self, policy: LiraPolicy):
        self.policy, self.sums, self.frames, self.handles = policy, {}, 0, []
        for i, block in enumerate(policy.decoder.blocks):
            block.bridge.record = True
            self.handles.append(block.bridge.register_forward_hook(self._hook(i)))

    def _hook(self, i):
        def hook(module, inputs, output):
            w = module.routed_weights  # (B, heads, H, W*M+1)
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
            block.bridge.record, block.bridge.routed_weights = False, None
            layers = lira.routing_table(cfg)[i][1] if cfg.condition != "task" else []
            mean = self.sums[i] / (self.frames * self.heads_queries)  # (W*M+1,)
            mass = lira.attention_mass(mean.view(1, 1, 1, -1), layers, cfg.queries)
            mass["gate"] = float(torch.tanh(block.bridge.gate).item())
            pfbs.append(mass)
        return {"frames": self.frames, "pfb": pfbs}


def grounding_probe(policy: LiraPolicy, envs: list, seeds: list, device) -> dict:
    """The grounding diagnostic: on the first frame of each held-out episode (the hand far from
    every cube, before the policy has acted), where aux_head puts the named cube, per layer read
    (LiraConfig.aux_layers). Returns {"frames", "layers": [{"median_cm", "wrong_cube"}]}:
    the median distance from the true named cube (cm) and the share of episodes whose estimate
    is nearer another cube. A run whose features picked the wrong cube shows it here; one whose
    features are right but whose actions are not does not."""
    errors, wrong = [], []
    for w0 in range(0, len(seeds), len(envs)):
        obs, infos, cubes = [], [], []
        for env, seed in zip(envs, seeds[w0:w0 + len(envs)]):
            o, info = env.reset(seed=int(seed))
            obs.append(o), infos.append(info), cubes.append(env.cube_positions())
        est = policy.predict_aux(obs_batch(obs, infos, device))[..., :3].cpu().numpy()
        for j, info in enumerate(infos):  # est[j]: (layers read, 3), the named cube per layer
            true = np.asarray(info["privileged"][:3])
            errors.append(np.linalg.norm(est[j] - true, axis=-1))
            dists = {c: np.linalg.norm(est[j] - p, axis=-1) for c, p in cubes[j].items()}
            wrong.append(np.stack([dists[c] for c in dists if c != info["target"]]).min(0)
                         < dists[info["target"]])
    errors, wrong = np.stack(errors), np.stack(wrong)  # (episodes, layers read)
    return {"frames": len(errors),
            "layers": [{"median_cm": float(np.median(errors[:, l]) * 100),
                        "wrong_cube": float(wrong[:, l].mean())} for l in range(errors.shape[1])]}


def format_grounding(g: dict) -> str:
    cells = "  ".join(f"{l + 1}: {m['median_cm']:.1f} cm, {m['wrong_cube']:.0%} wrong"
                      for l, m in enumerate(g["layers"]))
    return (f"[grounding] aux_head's named-cube estimate on the first frame of {g['frames']} "
            f"held-out episodes, per layer read: {cells}")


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
    other = sim.COLORS[(sim.COLORS.index(info["target"]) + 1) % len(sim.COLORS)]
    return {"target": other}


def evaluate_perturbations(policy, envs, seeds, tcfg, device, categories, levels) -> dict:
    table = {}
    for cat in categories:
        if cat == "grounding":
            r = evaluate(policy, envs, seeds, tcfg, device, grounding_options, phase="grounding")
            table["grounding"] = {"-": strip(r)}
            continue
        table[cat] = {}
        for level in levels:
            r = evaluate(policy, envs, seeds, tcfg, device,
                         lambda s, e, c=cat, lv=level: {"perturbation": (c, lv)},
                         phase=f"{cat} L{level}")
            table[cat][str(level)] = strip(r)
    return table


def strip(result: dict) -> dict:
    return {k: v for k, v in result.items() if k != "clips"}


def format_perturbations(table: dict, levels) -> str:
    lines = [f"{'category':<12}" + "".join(f"{'L' + str(l):>16}" for l in levels)]
    for cat, row in table.items():
        cells = []
        for l in levels if cat != "grounding" else ["-"]:
            r = row[str(l)]
            lo, hi = r["ci95"]
            cells.append(f"{100 * r['success_rate']:5.1f} [{100 * lo:3.0f},{100 * hi:3.0f}]")
        lines.append(f"{cat:<12}" + "".join(f"{c:>16}" for c in cells))
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# The routing study (python train.py --study): configurations x seeds, resumable
# ---------------------------------------------------------------------------------------------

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


CORE = ("one-to-one", "lira")  # the configurations that get every --study-seeds seed
SMOKE = {"image_size": 32, "width": 32, "heads": 2, "mlp_hidden": 64, "decoder_width": 32,
         "decoder_heads": 2, "decoder_mlp_hidden": 64, "keypoints": 4, "demos": 3, "steps": 6,
         "batch_size": 4, "eval_episodes": 2, "suite_episodes": 1, "eval_batch": 2,
         "workers": 1, "ckpt_every": 3, "warmup": 2, "log_every": 100.0, "eval_steps": 12}


def study_plan(names, seeds, other_seeds) -> list:
    """[(name, seed)] in the order they run: the core pair on the first three seeds, then every
    other configuration seed by seed, then the core pair's remaining seeds. A cut-off study has
    the most useful comparisons first."""
    first = [s for s in seeds if s in other_seeds] or list(seeds[:3])
    plan = [(n, s) for s in first for n in names if n in CORE]
    plan += [(n, s) for s in other_seeds for n in names if n not in CORE]
    plan += [(n, s) for s in seeds for n in names if n in CORE and (n, s) not in plan]
    return plan


def cli_flags(cfg: LiraConfig, tcfg: TrainConfig) -> list:
    """The flags that turn the tiny presets into (cfg, tcfg): what a run's command needs."""
    flags = []
    for obj, base in ((cfg, LiraConfig.tiny()), (tcfg, TrainConfig.tiny())):
        for f in fields(obj):
            v, b = getattr(obj, f.name), getattr(base, f.name)
            if v == b:
                continue
            flag = "--" + f.name.replace("_", "-")
            if isinstance(b, bool):
                flags.append(flag if v else "--no-" + f.name.replace("_", "-"))
            elif isinstance(b, tuple):
                flags += [flag, *map(str, v)]
            else:
                flags += [flag, str(v)]
    return flags


def run_command(cfg, tcfg, levels) -> str:
    return " ".join(["python train.py --tiny", *cli_flags(cfg, tcfg), "--perturb all",
                     "--levels", *map(str, levels)])


def study_record(name: str, cfg: LiraConfig, tcfg: TrainConfig, levels, metrics: dict) -> dict:
    """One run of docs/study.json: settings, the exact command, successes, attention, gates."""
    def counts(r):
        return {"successes": int(r["n_success"]), "episodes": int(r["n_episodes"])}

    def outcomes(r):  # per episode, in evaluation-seed order: pairs runs by episode seed
        return "".join("1" if e["success"] else "0" for e in r["episodes"])
    pert = metrics["perturbation"]
    att = metrics.get("attention", {"frames": 0, "pfb": []})
    return {
        "config": name, "routing": cfg.routing, "radius": cfg.radius, "queries": cfg.queries,
        "layers": cfg.layers, "seed": tcfg.seed, "command": run_command(cfg, tcfg, levels),
        "nominal": counts(metrics), "nominal_outcomes": outcomes(metrics),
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


def study_manifest(cfg, tcfg, args) -> dict:
    """What every run of a study shares; a study folder made with other settings is refused."""
    shared = {k: v for k, v in asdict(tcfg).items()
              if k not in ("out", "seed", "workers", "threads", "device", "log_every", "cache")}
    if not tcfg.key_share:  # uniform sampling, as before these settings existed: left out,
        del shared["key_share"], shared["key_frames"], shared["key_events"]  # older studies match
    model = {k: v for k, v in asdict(cfg).items() if k not in ("routing", "radius", "queries")}
    return json.loads(json.dumps({"model": model, "train": shared, "levels": list(args.levels)}))


def run_study(cfg: LiraConfig, tcfg: TrainConfig, args) -> int:
    names = args.study_configs or list(study_configs(cfg.queries))
    unknown = [n for n in names if n not in study_configs(cfg.queries)]
    if unknown:
        raise ValueError(f"--study-configs {' '.join(unknown)}: unknown; expected some of "
                         f"{' '.join(study_configs(cfg.queries))}")
    seeds, other_seeds = list(args.study_seeds), list(args.study_other_seeds)
    for s in seeds + other_seeds:
        replace(tcfg, seed=s)  # validates every seed before any work
    plan = study_plan(names, seeds, other_seeds)
    root = tcfg.out
    os.makedirs(root, exist_ok=True)
    manifest = study_manifest(cfg, tcfg, args)
    path = os.path.join(root, "study-manifest.json")
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        if old != manifest:
            diff = sorted(k for part in ("model", "train") for k in manifest[part]
                          if old.get(part, {}).get(k) != manifest[part][k])
            diff += ["levels"] if old.get("levels") != manifest["levels"] else []
            raise ValueError(f"{root} holds a study made with other settings ({', '.join(diff)}); "
                             f"use another --out or the same flags")
    else:
        write_json(manifest, path)
    report_dir = args.report or root
    # runs recorded in the report (e.g. docs/study.json, committed by an earlier session) count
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
        if args.report_only:
            continue
        os.makedirs(t.out, exist_ok=True)
        lock = os.path.join(t.out, "study-run.lock")  # two studies side by side: one per run
        holder = try_lock(lock)
        if holder is not None:
            log(f"[study] {k + 1}/{len(plan)} {name} seed {seed}: process {holder} is running "
                f"it; skipped (its report has it when it ends)")
            continue
        try:
            if os.path.exists(record_path):  # finished by another process since the check
                with open(record_path) as f:
                    records.append(json.load(f))
                continue
            record = study_run(name, c, t, args, k, len(plan))
        finally:
            os.remove(lock)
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


def study_run(name: str, c: LiraConfig, t: TrainConfig, args, k: int, n: int) -> dict:
    """Run k of n: trains (or resumes its checkpoint), evaluates, writes study-record.json."""
    resume = "" if os.path.exists(os.path.join(t.out, "checkpoint.pt")) else None
    run_args = argparse.Namespace(**{**vars(args), "resume": resume, "perturb": "all"})
    log(f"\n[study] {k + 1}/{n} {name} seed {t.seed}" +
        (" (resuming its checkpoint)" if resume is not None else ""))
    t_run = time.perf_counter()
    metrics = run_one(c, t, run_args)
    record = study_record(name, c, t, args.levels, metrics)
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


def study_stats(records: list, names: list) -> dict:
    by = {n: [r for r in records if r["config"] == n] for n in names}
    base = {r["seed"]: np.array([int(c) for c in r["nominal_outcomes"]]) for r in by.get("one-to-one", [])}
    base_suite = {r["seed"]: np.array([int(c) for c in suite_outcomes(r)])
                  for r in by.get("one-to-one", [])}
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
        row = {"seeds": [r["seed"] for r in runs], "nominal": [k, e, *wilson(k, e)],
               "per_category": cats, "grounding": grounding,
               "nominal_per_seed": [r["nominal"]["successes"] / r["nominal"]["episodes"] for r in runs],
               "suite": [ks, es, *wilson(ks, es)] if es else None,
               "suite_per_seed": [x.count("1") / len(x) for x in suite if x]}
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
    if report.get("manifest") != manifest:
        raise ValueError(f"{path} holds a study made with other settings; use another --report "
                         f"or the same flags")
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
    write_json({"manifest": manifest, "runs": records, "stats": stats,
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
# python train.py --profile: where the time goes (a benchmark, not a test)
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
    flat = {k: np.concatenate([e[k] for e in episodes]) for k in DEMO_KEYS}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        np.savez(os.path.join(tmp, "d.npz"), **flat)
        with np.load(os.path.join(tmp, "d.npz")) as data:
            _ = {k: data[k] for k in data.files}
        out["save+reload"] = time.perf_counter() - t0
    out["workers_wall"] = wall
    return {"per_frame_ms": {k: 1e3 * v / frames for k, v in out.items()}, "frames": frames,
            "episodes": n}


def profile_training(cfg: LiraConfig, tcfg: TrainConfig, data: "ChunkDataset", steps: int,
                     device, split: bool = True) -> dict:
    """Milliseconds per training step, split into data, vision, VLM, decoder, heads+loss,
    backward and optimizer (medians would hide the data stalls, so these are means). With
    split=False the same loop runs without the per-module timers (a bare loop)."""
    torch.manual_seed(tcfg.seed)
    policy = build_policy(cfg, tcfg).to(device)
    policy.set_normalization(data.d["actions"], data.d["proprio"], data.aux, data.scene)
    sw = Stopwatch()
    if isinstance(policy, LiraPolicy) and split:
        for cam in policy.vlm.cameras:
            sw.hook(cam, "vision")
        sw.hook(policy.vlm, "vlm+vision")
        sw.hook(policy.decoder, "decoder")
    if split:
        sw.hook(policy, "forward")
    opt = torch.optim.AdamW(policy.parameters(), lr=tcfg.lr, fused=device.type in ("cpu", "cuda"))
    ema = WeightAverage(policy, tcfg.ema)
    gen = torch.Generator().manual_seed(0)
    warm = 5
    for step in range(steps + warm):
        if step == warm:
            sw.total.clear()
            t_start = time.perf_counter()
        with sw("data"):
            idx = data.sample(tcfg, gen)  # (B,)
            batch = data.batch(idx)
            if tcfg.augment:
                batch = random_shift(batch, tcfg.augment, gen)
            batch = to_device(batch, device)
        loss, _ = policy(batch)
        with sw("backward"):
            opt.zero_grad(set_to_none=True)
            loss.backward()
        with sw("optimizer"):
            if tcfg.grad_clip > 0:
                nn.utils.clip_grad_norm_(policy.parameters(), tcfg.grad_clip)
            opt.step()
            ema.update(policy)
    wall = time.perf_counter() - t_start
    if not split:
        return {"ms_per_step": 1e3 * wall / steps}
    t = {k: 1e3 * v / steps for k, v in sw.total.items()}
    split = {"data": t["data"]}
    if "vlm+vision" in t:
        split.update({"vision": t["vision"], "vlm": t["vlm+vision"] - t["vision"],
                      "decoder": t["decoder"],
                      "heads+loss": t["forward"] - t["vlm+vision"] - t["decoder"]})
    else:
        split["forward"] = t["forward"]
    split.update({"backward": t["backward"], "optimizer": t["optimizer"]})
    split["other"] = 1e3 * wall / steps - sum(split.values())
    return {"ms_per_step": 1e3 * wall / steps, "split_ms": split, "steps": steps,
            "batch_size": tcfg.batch_size, "threads": torch.get_num_threads()}


def run_profile(cfg: LiraConfig, tcfg: TrainConfig, args) -> int:
    device = pick_device(tcfg.device)
    n = min(tcfg.demos, args.profile_demos)
    log(f"[profile] demo collection: {n} episodes in process (timed per part), then again with "
        f"{tcfg.workers} workers")
    demo = profile_demos(sim_config(cfg), tcfg, n)
    for k, v in demo["per_frame_ms"].items():
        log(f"  {k:<14} {v:7.3f} ms/frame")
    small = replace(tcfg, demos=n, cache=os.path.join(tcfg.out, "profile-cache"))
    demos = load_or_collect_demos(sim_config(cfg), small)
    data = ChunkDataset(demos, cfg)
    log(f"[profile] training step: {args.profile_steps} steps at batch {tcfg.batch_size}, "
        f"{torch.get_num_threads()} threads, {device}")
    prof = profile_training(cfg, tcfg, data, args.profile_steps, device)
    for k, v in prof["split_ms"].items():
        log(f"  {k:<14} {v:7.2f} ms")
    log(f"  {'total':<14} {prof['ms_per_step']:7.2f} ms/step")
    prof["bare_loop_ms_per_step"] = profile_training(cfg, tcfg, data, args.profile_steps, device,
                                                     split=False)["ms_per_step"]
    log(f"  {'bare loop':<14} {prof['bare_loop_ms_per_step']:7.2f} ms/step (the same loop without "
        f"the timers)")
    # the same steps through train() itself (logging, checkpoint, history), back to back
    with tempfile.TemporaryDirectory() as tmp:
        torch.manual_seed(tcfg.seed)
        policy = build_policy(cfg, tcfg).to(device)
        policy.set_normalization(data.d["actions"], data.d["proprio"], data.aux, data.scene)
        short = replace(tcfg, steps=args.profile_steps, warmup=1, ckpt_every=args.profile_steps,
                        log_every=1e9)
        t0 = time.perf_counter()
        train(policy, data, cfg, short, device, tmp)
        prof["train_loop_ms_per_step"] = 1e3 * (time.perf_counter() - t0) / args.profile_steps
    log(f"  {'train() itself':<14} {prof['train_loop_ms_per_step']:7.2f} ms/step (the same number "
        f"of steps, its first steps and one checkpoint included)")
    os.makedirs(tcfg.out, exist_ok=True)
    write_json({"demos": demo, "train_step": prof, "config": asdict(cfg),
                "train_config": asdict(tcfg), "versions": versions()},
               os.path.join(tcfg.out, "profile.json"))
    log(f"[profile] wrote {os.path.join(tcfg.out, 'profile.json')}")
    return 0


# ---------------------------------------------------------------------------------------------
# Artifacts
# ---------------------------------------------------------------------------------------------

def write_loss_curve(history, out: str):
    with open(os.path.join(out, "loss.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "loss", "action_l1", "aux_l1", "lr"])
        w.writerows(history)
    from PIL import Image, ImageDraw
    W, H, pad = 640, 320, 40
    img = Image.new("RGB", (W, H), "white")
    draw = ImageDraw.Draw(img)
    steps = np.array([h[0] for h in history])
    loss = np.log10(np.maximum([h[1] for h in history], 1e-6))
    k = max(1, len(loss) // 200)  # smooth over windows for a readable curve
    loss_s = np.convolve(loss, np.ones(k) / k, mode="valid")
    steps_s = steps[k - 1:]
    lo, hi = loss_s.min(), loss_s.max() + 1e-9
    pts = [(pad + (W - 2 * pad) * (s - steps_s[0]) / max(1, steps_s[-1] - steps_s[0]),
            H - pad - (H - 2 * pad) * (v - lo) / (hi - lo)) for s, v in zip(steps_s, loss_s)]
    draw.rectangle([pad, pad, W - pad, H - pad], outline="black")
    if len(pts) > 1:
        draw.line(pts, fill=(200, 30, 30), width=2)
    draw.text((pad, 10), f"training loss (log10, smoothed over {k}); steps {int(steps[0])}-"
                         f"{int(steps[-1])}", fill="black")
    draw.text((pad, H - pad + 8), f"log10 loss from {lo:.2f} to {hi:.2f}", fill="black")
    img.save(os.path.join(out, "loss.png"))


def write_gif(clips: dict, out: str, scale: int = 3):
    """Both cameras side by side, instruction and outcome on top; success first, then failure."""
    from PIL import Image, ImageDraw
    frames = []
    for key in ("success", "failure"):
        if key not in clips:
            continue
        images, instruction = clips[key]
        for im in images:
            h, w, _ = im.shape
            canvas = Image.new("RGB", (w * scale, h * scale + 28), "black")
            canvas.paste(Image.fromarray(im).resize((w * scale, h * scale), Image.NEAREST), (0, 28))
            draw = ImageDraw.Draw(canvas)
            draw.text((4, 2), instruction, fill="white")
            draw.text((4, 14), f"{key} (agentview | wrist)",
                      fill=(90, 230, 90) if key == "success" else (240, 90, 90))
            frames.append(canvas)
    if frames:
        frames[0].save(os.path.join(out, "rollout.gif"), save_all=True, append_images=frames[1:],
                       duration=50, loop=0)


def versions() -> dict:
    import mujoco
    return {"python": platform.python_version(), "torch": torch.__version__,
            "mujoco": mujoco.__version__, "numpy": np.__version__, "platform": platform.platform()}


def write_json(obj, path):
    tmp = f"{path}.{os.getpid()}.tmp"  # per process: two studies side by side share a report
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, allow_nan=False)  # NaN is not JSON: fail loudly
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# The command line
# ---------------------------------------------------------------------------------------------

def field_comments(cls) -> dict:
    """{field: its trailing comment} read from the dataclass source: the help text of each flag."""
    import inspect
    import re
    found = re.findall(r"^\s+(\w+): [^=]+=.*?#\s*(.*)$", inspect.getsource(cls), re.M)
    return dict(found)


def add_dataclass_flags(parser, cls, title):
    """One flag per dataclass field (underscores -> dashes); unset flags keep the preset's value."""
    group = parser.add_argument_group(title)
    comments = field_comments(cls)
    for f in fields(cls):
        flag = "--" + f.name.replace("_", "-")
        default, doc = f.default, comments.get(f.name, "")
        helptext = f"{doc} (class default {default!r})" if doc else f"(class default {default!r})"
        helptext = helptext.replace("%", "%%")
        if isinstance(default, bool):
            group.add_argument(flag, action=argparse.BooleanOptionalAction, default=None,
                               help=helptext)
        elif isinstance(default, tuple):
            group.add_argument(flag, type=int, nargs="*", default=None, metavar="N", help=helptext)
        else:
            group.add_argument(flag, type=type(default), default=None, help=helptext,
                               metavar=type(default).__name__.upper())


def build_parser():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tiny", action="store_true", help="the tiny preset (the default)")
    p.add_argument("--paper", action="store_true",
                   help="the paper-sized model: A=7 (LIBERO), so it needs --action-dim 4 for "
                        "sim.py, and a GPU")
    p.add_argument("--resume", nargs="?", const="", default=None, metavar="CHECKPOINT",
                   help="continue training from CHECKPOINT (default OUT/checkpoint.pt)")
    p.add_argument("--eval-only", default=None, metavar="CHECKPOINT",
                   help="skip demos and training; evaluate CHECKPOINT")
    p.add_argument("--perturb", default=None, metavar="CATEGORY|all",
                   help=f"also evaluate under perturbations: one of {sim.CATEGORIES}, "
                        f"'grounding', or 'all'")
    p.add_argument("--levels", type=int, nargs="+", default=None,
                   help="perturbation levels (default 1 3 5; with --study 1 2 3 4 5)")
    p.add_argument("--profile", action="store_true",
                   help="time demo collection and one training step per part (a benchmark)")
    p.add_argument("--profile-steps", type=int, default=50, metavar="N",
                   help="training steps timed by --profile")
    p.add_argument("--profile-demos", type=int, default=20, metavar="N",
                   help="episodes timed by --profile")
    p.add_argument("--study", action="store_true",
                   help="the routing study: --study-configs x seeds, each run in OUT/NAME-seedK "
                        "with the whole perturbation suite; finished runs are skipped on restart")
    p.add_argument("--study-configs", nargs="+", default=None, metavar="NAME",
                   help="configurations (default all): one-to-one two-layer lira four-layer "
                        "global last-layer last-layer-3M")
    p.add_argument("--study-seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], metavar="K",
                   help="seeds of one-to-one and lira")
    p.add_argument("--study-other-seeds", type=int, nargs="+", default=[0, 1, 2], metavar="K",
                   help="seeds of the other configurations")
    p.add_argument("--report", default=None, metavar="DIR",
                   help="where --study writes study.json, study.png, study.md and the heatmaps "
                        "(default OUT)")
    p.add_argument("--report-only", action="store_true",
                   help="with --study: rewrite the report from the finished runs; run nothing")
    p.add_argument("--smoke", action="store_true",
                   help="tiny sizes, steps and episode counts (for tests); explicit flags win")
    p.add_argument("--compare", action="store_true",
                   help="train one-to-one and LIRA on the same demos; evaluate on the same seeds")
    add_dataclass_flags(p, LiraConfig, "model (LiraConfig)")
    add_dataclass_flags(p, TrainConfig, "training (TrainConfig)")
    return p


def configs_from_args(args):
    def overrides(cls):
        return {f.name: getattr(args, f.name) for f in fields(cls)
                if getattr(args, f.name, None) is not None}
    model_kw, train_kw = overrides(LiraConfig), overrides(TrainConfig)
    cfg = LiraConfig.paper_sized(**model_kw) if args.paper else LiraConfig.tiny(**model_kw)
    tcfg = TrainConfig.tiny(**train_kw)
    return cfg, tcfg


def pick_device(name: str):
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        if getattr(torch.backends, "mps", None) and torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    return torch.device(name)


def make_envs(cfg: LiraConfig, tcfg: TrainConfig) -> list:
    sim_cfg = sim_config(cfg)
    if tcfg.eval_steps:
        sim_cfg = replace(sim_cfg, max_steps=tcfg.eval_steps)
    return [sim.PickPlaceEnv(sim_cfg) for _ in range(min(tcfg.eval_batch, max(1, tcfg.eval_episodes)))]


def sim_config(cfg: LiraConfig) -> sim.SimConfig:
    return sim.SimConfig(image_size=cfg.image_size)


def check_sim_shapes(cfg: LiraConfig):
    if cfg.action_dim != sim.ACTION_DIM or cfg.proprio_dim != sim.PROPRIO_DIM:
        raise ValueError(f"the model has action_dim={cfg.action_dim}, proprio_dim="
                         f"{cfg.proprio_dim}; sim.py needs {sim.ACTION_DIM} and {sim.PROPRIO_DIM}")


def run_one(cfg: LiraConfig, tcfg: TrainConfig, args, demos=None, rank=0, world=1,
            demos_s=0.0) -> dict:
    """Demos (unless given, with the seconds they took) -> training -> evaluation, artifacts in
    tcfg.out. Returns metrics."""
    os.makedirs(tcfg.out, exist_ok=True)
    device = pick_device(tcfg.device)
    phases = {}
    resume = None
    ckpt_path = os.path.join(tcfg.out, "checkpoint.pt")
    if args.resume is not None:
        path = args.resume or ckpt_path
        policy, resume = load_policy(path, cfg)
        if "optimizer" not in resume or "train_state_dict" not in resume:
            raise ValueError(f"{path}: holds weights but no training state to resume from")
        tcfg = replace(tcfg, **{k: v for k, v in resume["train_config"].items()
                                if k in ("seed", "demos", "demo_noise", "target", "obs")})
    t0 = time.perf_counter()
    if demos is None:
        demos = load_or_collect_demos(sim_config(cfg), tcfg, rank)
    phases["demos_s"] = time.perf_counter() - t0 + demos_s
    log(f"[demos] {len(demos['lengths'])} successful episodes of {tcfg.demos}, "
        f"{int(demos['lengths'].sum())} frames, mean length {demos['lengths'].mean():.1f}, "
        f"cache {demos['cache']}, {phases['demos_s']:.1f}s")
    torch.manual_seed(tcfg.seed)
    if resume is None:
        policy = build_policy(cfg, tcfg)
        policy.set_normalization(demos["actions"], demos["proprio"], *aux_targets(demos))
    policy.to(device)
    n_params = lira.count_parameters(policy)
    log(f"[model] {type(policy).__name__} routing={cfg.routing} r={cfg.radius} "
        f"parameters {n_params:,} device {device}")
    data = ChunkDataset(demos, cfg)
    t0 = time.perf_counter()
    history = train(policy, data, cfg, tcfg, device, tcfg.out, resume, rank, world)
    phases["train_s"] = time.perf_counter() - t0
    routing = routing_label(cfg, "lira" if tcfg.obs == "pixels" else "privileged")
    metrics = {"routing": routing, "radius": cfg.radius, "parameters": n_params,
               "train_steps": tcfg.steps, "config": asdict(cfg), "train_config": asdict(tcfg),
               "versions": versions(), "demo_cache": demos["cache"]}
    if world > 1:  # both ranks must hold the same weights after DDP training
        digest = hashlib.sha256(b"".join(p.detach().cpu().numpy().tobytes()
                                         for p in policy.parameters())).hexdigest()
        digests = [None] * world
        torch.distributed.all_gather_object(digests, digest)
        metrics["ddp"] = {"world_size": world, "weight_sha256": digests}
    if rank == 0:
        write_loss_curve(history, tcfg.out)
        metrics.update(evaluate_and_report(policy, cfg, tcfg, args, device, phases))
        write_json(metrics, os.path.join(tcfg.out, "metrics.json"))
    return metrics


def evaluate_and_report(policy, cfg, tcfg, args, device, phases) -> dict:
    envs = make_envs(cfg, tcfg)
    seeds = list(range(tcfg.eval_seed, tcfg.eval_seed + tcfg.eval_episodes))
    options_for = (lambda s, e: {"target": tcfg.target}) if tcfg.target else None
    t0 = time.perf_counter()
    probe = AttentionProbe(policy) if isinstance(policy, LiraPolicy) else None
    result = evaluate(policy, envs, seeds, tcfg, device, options_for, record=True)
    phases["eval_s"] = time.perf_counter() - t0
    write_gif(result.pop("clips"), tcfg.out)
    out = dict(result)
    fails = ", ".join(f"{st} {k}" for st, k in result["failures_by_stage"].items())
    log(f"[eval] failures by the furthest stage reached (and where the hand ended): {fails}")
    if probe is not None:  # measured on the nominal held-out frames the policy re-planned on
        out["attention"] = probe.close()
        log(format_attention(out["attention"]))
    if isinstance(policy, LiraPolicy) and policy.aux_head is not None:
        out["grounding_probe"] = grounding_probe(policy, envs, seeds, device)
        log(format_grounding(out["grounding_probe"]))
    if args.perturb:
        cats = list(sim.CATEGORIES) + ["grounding"] if args.perturb == "all" else [args.perturb]
        suite_seeds = seeds[:tcfg.suite_episodes or len(seeds)]
        t0 = time.perf_counter()
        out["perturbation"] = evaluate_perturbations(policy, envs, suite_seeds, tcfg, device,
                                                     cats, args.levels)
        phases["perturb_s"] = time.perf_counter() - t0
        log("\n" + format_perturbations(out["perturbation"], args.levels))
    for env in envs:
        env.close()
    out["phases"] = phases
    return out


def routing_label(cfg: LiraConfig, policy_kind: str) -> str:
    return cfg.routing if policy_kind != "privileged" else "privileged MLP (no routing)"


def summary(metrics: dict) -> str:
    lo, hi = metrics["ci95"]
    ph = metrics["phases"]
    radius = metrics["radius"] if metrics["routing"] == "lira" else "-"
    return (f"{metrics['routing']:<11} r={radius}  params {metrics['parameters']:>9,}  "
            f"steps {metrics['train_steps']:>6}  demos {ph.get('demos_s', 0):6.1f}s  "
            f"train {ph.get('train_s', 0):6.1f}s  eval {ph.get('eval_s', 0):6.1f}s  success "
            f"{metrics['n_success']}/{metrics['n_episodes']} = {100 * metrics['success_rate']:.1f}% "
            f"[{100 * lo:.1f}, {100 * hi:.1f}]  mean length {metrics['mean_length']:.1f}")


class TrainingFailed(RuntimeError):
    """A run that started correctly but cannot go on (a non-finite loss): exit code 1."""


def main(argv=None) -> int:
    """Exit codes: 0 done; 1 the run failed (e.g. a non-finite loss); 2 bad input, refused
    before any expensive work; 130 interrupted (Ctrl-C), finished work kept."""
    args = build_parser().parse_args(argv)
    try:
        return _main(args)
    except (ValueError, FileNotFoundError, NotADirectoryError, FileExistsError) as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    except TrainingFailed as e:
        print(f"train.py: failed: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"\ntrain.py: interrupted; {interrupted_state(args)}", file=sys.stderr)
        return 130


def interrupted_state(args) -> str:
    """What an interrupted run left behind, said truthfully."""
    out = getattr(args, "out", None) or TrainConfig.out
    if args.eval_only:
        return "nothing was written (evaluation only); run the command again"
    if getattr(args, "study", False):
        return f"finished runs are kept under {out}; the same command resumes the study"
    found = [os.path.join(root, "checkpoint.pt") for root, _, files in os.walk(out)
             if "checkpoint.pt" in files] if os.path.isdir(out) else []
    if not found:
        return "no checkpoint had been written yet; run the command again"
    return (f"the last complete checkpoint is intact ({', '.join(sorted(found))}); add --resume "
            f"to continue from it")


def check_output_dir(path: str, what: str):
    """Refuse, before any work, a directory that cannot be created or written."""
    probe = os.path.abspath(path)
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise NotADirectoryError(f"{what} {path}: {probe} is a file, expected a directory")
    if not os.access(probe, os.W_OK):
        raise ValueError(f"{what} {path}: {probe} is not writable")


def check_device(name: str):
    """--device: auto, cpu, cuda[:k] or mps, and available on this machine."""
    if name == "auto":
        return
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise ValueError(f"device={name!r}: expected auto, cpu, cuda, cuda:K or mps") from None
    if dev.type == "cuda" and (not torch.cuda.is_available() or
                               (dev.index or 0) >= torch.cuda.device_count()):
        raise ValueError(f"device={name!r}: no such CUDA device here "
                         f"({torch.cuda.device_count()} found); use --device cpu or auto")
    if dev.type == "mps" and not (getattr(torch.backends, "mps", None)
                                  and torch.backends.mps.is_available()):
        raise ValueError(f"device={name!r}: MPS is not available here; use --device cpu or auto")
    if dev.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"device={name!r}: expected auto, cpu, cuda, cuda:K or mps")


def model_flags_given(args) -> list:
    return ["--" + f.name.replace("_", "-") for f in fields(LiraConfig)
            if getattr(args, f.name, None) is not None] + (["--paper"] if args.paper else [])


def _main(args) -> int:
    if args.smoke:
        for k, v in SMOKE.items():
            if getattr(args, k, None) is None:
                setattr(args, k, v)
    if args.study:
        if args.layers is None:
            args.layers = 8  # r = 1 then covers 3 of 8 layers: "local" means something
        if args.levels is None:
            args.levels = [1, 2, 3, 4, 5]
        if args.suite_episodes is None:
            args.suite_episodes = 20
        if args.out is None:
            args.out = "runs/study"
        clash = [f for f in ("--routing", "--radius", "--seed", "--eval-only", "--compare",
                             "--resume", "--perturb")
                 if getattr(args, f[2:].replace("-", "_")) not in (None, False)]
        if clash:
            raise ValueError(f"--study chooses {', '.join(clash)} itself; drop them")
    if args.levels is None:
        args.levels = [1, 3, 5]
    if args.eval_only and not os.path.isfile(args.eval_only):
        raise FileNotFoundError(f"--eval-only {args.eval_only}: no such checkpoint file")
    if args.eval_only and model_flags_given(args):
        raise ValueError(f"--eval-only takes the model from its checkpoint; drop "
                         f"{' '.join(model_flags_given(args))}")
    cfg, tcfg = configs_from_args(args)
    check_device(tcfg.device)
    check_output_dir(tcfg.out, "--out")
    check_output_dir(tcfg.cache, "--cache")
    if tcfg.n_action_steps > cfg.chunk:
        raise ValueError(f"n_action_steps={tcfg.n_action_steps}: expected at most the chunk "
                         f"length H = {cfg.chunk}")
    if args.profile_steps < 1 or args.profile_demos < 1:
        raise ValueError(f"--profile-steps {args.profile_steps} --profile-demos "
                         f"{args.profile_demos}: expected positive integers")
    valid = set(sim.CATEGORIES) | {"grounding", "all"}
    if args.perturb is not None and args.perturb not in valid:
        raise ValueError(f"--perturb {args.perturb!r}: expected one of {sorted(valid)}")
    if any(not 1 <= lv <= 5 for lv in args.levels):
        raise ValueError(f"--levels {args.levels}: expected levels between 1 and 5")
    check_sim_shapes(cfg)
    if tcfg.threads:
        torch.set_num_threads(tcfg.threads)
    t_start = time.perf_counter()
    if args.profile:
        return run_profile(cfg, tcfg, args)
    if args.study:
        return run_study(cfg, tcfg, args)
    if args.eval_only:
        policy, payload = load_policy(args.eval_only)
        cfg = policy.cfg
        device = pick_device(tcfg.device)
        policy.to(device)
        os.makedirs(tcfg.out, exist_ok=True)
        metrics = {"routing": routing_label(cfg, payload.get("policy", "lira")),
                   "radius": cfg.radius, "parameters": lira.count_parameters(policy),
                   "train_steps": int(payload.get("step", 0)), "checkpoint": args.eval_only,
                   "versions": versions()}
        metrics.update(evaluate_and_report(policy, cfg, tcfg, args, device, {}))
        write_json(metrics, os.path.join(tcfg.out, "metrics.json"))
        log("\n" + summary(metrics))
        return 0
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend=backend)
    try:
        if args.compare:
            t0 = time.perf_counter()
            demos = load_or_collect_demos(sim_config(cfg), tcfg, rank)
            demos_s = time.perf_counter() - t0  # collected once, shared by both runs
            rows = []
            for routing in ("one-to-one", "lira"):
                c = replace(cfg, routing=routing)
                t = replace(tcfg, out=os.path.join(tcfg.out, routing))
                log(f"\n===== {routing} =====")
                rows.append(run_one(c, t, args, demos, rank, world, demos_s))
            if rank == 0:
                log("\n===== compare (same demos, same evaluation seeds) =====")
                for m in rows:
                    log(summary(m))
                write_json([{k: v for k, v in m.items() if k != "episodes"} for m in rows],
                           os.path.join(tcfg.out, "compare.json"))
        else:
            m = run_one(cfg, tcfg, args, None, rank, world)
            if rank == 0:
                log(f"\n===== summary (total {time.perf_counter() - t_start:.0f}s) =====")
                log(summary(m))
        if world > 1:  # the other ranks wait for rank 0's evaluation, then all leave together
            torch.distributed.barrier()
    finally:
        if world > 1:
            torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
