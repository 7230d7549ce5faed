"""pretrain.py: the VLM stand-in learns to say where things are, before any action.

    python pretrain.py                     # docs/tinyvlm-L4.pt's recipe: -> runs/vlm-L4/vlm.pt
    python pretrain.py --layers 8          # -> runs/vlm-L8/vlm.pt
    python train.py --tiny --vlm-checkpoint runs/vlm-L4/vlm.pt   # a policy on top of it
    python pretrain.py --task two-step     # docs/tinyvlm-two-L4.pt's: -> runs/vlm-two-L4/vlm.pt

The paper fine-tunes a pretrained VLM that arrives able to read "the red cube"; none can be
downloaded here. So TinyVLM is pretrained on questions about frames of scripted episodes (scene
seeds that no demo or evaluation uses): the instruction alone ("put the red cube on the
plate": where are that cube and the plate), "where does the red cube sit", "where does the
plate sit". Each place is one 1 cm bin per axis (position_bins), read by a linear head from
every layer's pooled LIRA Queries; never an action. The VLM is LiraConfig.tiny()'s, with FiLM
and the words first: without them a linear probe of its queries placed the named cube 3.6-4.5
cm off, not 1.0-1.4 (docs/recipe.md). That probe (layer_probe: a ridge regression per layer,
on scenes no demo, evaluation or question uses) is printed here and kept in vlm.pt and
vqa.json: a policy with --vlm cached reads this VLM unchanged.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
import torch.nn as nn

import lira
import plumbing
import sim
import train
from lira import LiraConfig, LiraPolicy
from plumbing import log
from train import TrainConfig


# ---------------------------------------------------------------------------------------------
# The questions: "where is it?" about a frame of an expert episode, answered from its true state
# ---------------------------------------------------------------------------------------------
QUESTION_TYPES = ("instruction", "cube", "plate")  # what a question asks the place of
QUESTION_WORDS = ("where", "does", "sit")
BIN_M = 0.01  # an answer is one bin per axis, 1 cm wide
BINS = 33  # bins 0..32 per axis, centred at -0.16 + b * BIN_M: the region (+-0.12 m), a margin


def position_bins(xy) -> np.ndarray:
    """int (..., 2): the bin of each coordinate of xy (..., 2) in m, clipped to 0..BINS-1."""
    b = np.round((np.asarray(xy, np.float64) + (BINS - 1) / 2 * BIN_M) / BIN_M)
    return np.clip(b, 0, BINS - 1).astype(np.int64)


def bin_centres(bins) -> np.ndarray:
    """float (..., 2) in m: the centre of each bin, position_bins' inverse to within 0.5 cm."""
    return np.asarray(bins, np.float64) * BIN_M - (BINS - 1) / 2 * BIN_M


def grounding_question(kind, cubes, plate, instruction, target, rng):
    """(question, xy (2,) m) of one QUESTION_TYPES kind about a frame: cubes {colour: xyz},
    plate top xyz, the episode's instruction and the cube it names. "instruction" asks with
    the instruction alone (the words the action stage reads), answered by the named cube's
    place, so nothing but grounding the colour word in the images answers it."""
    if kind == "instruction":
        return instruction, np.asarray(cubes[target][:2])
    if kind == "cube":
        cube = sim.COLORS[rng.integers(3)]
        return f"where does the {cube} cube sit", np.asarray(cubes[cube][:2])
    if kind == "plate":
        return "where does the plate sit", np.asarray(plate[:2])
    raise ValueError(f"kind={kind!r}: expected one of {QUESTION_TYPES}")


def frame_questions(demos, frames, rng, kinds=None):
    """[(kind, question, xy)] for frame indices of a cached_demos dict: a kind drawn per frame
    (instruction 1/2, cube 3/8, plate 1/8; or kinds[j]), asked about that frame. The instruction
    is answered by the cube of the step in progress (step_target): the one it names, or of two
    steps the first until it rests on the plate, then the second."""
    episode = np.repeat(np.arange(len(demos["lengths"])), demos["lengths"])
    out = []
    for j, f in enumerate(frames):
        kind = QUESTION_TYPES[rng.choice(3, p=(0.5, 0.375, 0.125))] if kinds is None else kinds[j]
        cubes = dict(zip(sim.COLORS, demos["cubes"][f].reshape(3, 3).astype(np.float64)))
        instruction = str(demos["instructions"][episode[f]])
        out.append((kind, *grounding_question(kind, cubes, demos["privileged"][f, 3:6], instruction,
                                              step_target(demos, f), rng)))
    return out


def step_target(demos, f: int) -> str:
    """The colour of the cube frame f's step is about: the one at its privileged state's
    position (sim's env.target when the frame was recorded)."""
    cubes = demos["cubes"][f].reshape(3, 3)  # red, green, blue centres
    return sim.COLORS[int(np.linalg.norm(cubes - demos["privileged"][f, :3], axis=1).argmin())]


# ---------------------------------------------------------------------------------------------
# The pretraining: a head on every layer's pooled LIRA Queries, one cross entropy per layer
# ---------------------------------------------------------------------------------------------

@dataclass
class PretrainConfig:
    """What pretrain.py adds to TrainConfig: the questions and their optimisation."""
    vqa_scenes: int = plumbing.opt(300, "expert episodes (scene seeds sim.VQA_SEED + j) asked "
                                  "about", "pretraining", 1, sim.VQA_HELD_OUT)
    vqa_steps: int = plumbing.opt(3000, "pretraining steps", "pretraining", 1)
    vqa_batch: int = plumbing.opt(64, "questions per pretraining batch", "pretraining", 1)
    vqa_lr: float = plumbing.opt(2e-3, "peak AdamW learning rate of the pretraining", "pretraining")
    vqa_eval: int = plumbing.opt(600, "held-out questions, n/3 of each type", "pretraining",
                                len(QUESTION_TYPES), 20_000)  # 1000 scenes

    def __post_init__(self):
        plumbing.check_ranges(self)
        if self.vqa_lr <= 0:
            raise ValueError(f"vqa_lr={self.vqa_lr}: expected a number > 0")


def vqa_words() -> int:
    """Tokens the longest question needs (a training instruction, asked alone)."""
    return max(max(len(sim.instruction_words(t)) for t in sim.all_instructions(0)),
               len(sim.instruction_words("where does the green cube sit")))


class QuestionSet:
    """Frames of expert episodes and grounding questions about them, drawn afresh for every
    batch; the answer of each is the bins (position_bins) of the place asked about, one per
    axis, and the plate's (a second answer, counted where the question is the instruction)."""

    def __init__(self, demos: dict, cfg: LiraConfig):
        self.d, self.cfg, self.n = demos, cfg, int(demos["lengths"].sum())

    def sample(self, tcfg, generator: torch.Generator):
        frames = torch.randint(self.n, (tcfg.batch_size,), generator=generator).numpy()
        seed = int(torch.randint(2**31, (1,), generator=generator))
        return frames, frame_questions(self.d, frames, np.random.default_rng(seed))

    def batch(self, sample) -> dict:
        frames, questions = sample
        xy = np.stack([a for _, _, a in questions])  # (B, 2) m
        return {"agentview": torch.from_numpy(self.d["agentview"][frames]),  # (B, px, px, 3)
                "wrist": torch.from_numpy(self.d["wrist"][frames]),
                "words": lira.tokenize([q for _, q, _ in questions], self.cfg.max_words),
                "targets": torch.from_numpy(position_bins(xy)),  # (B, 2) bin ids
                "plate": torch.from_numpy(position_bins(self.d["privileged"][frames, 3:5])),
                "names_plate": torch.tensor([k == "instruction" for k, _, _ in questions])}  # (B,)


class LayerwiseLinear(nn.Module):
    """L independent linear maps, one per layer: (B, L, n_in) -> (B, L, n_out)."""

    def __init__(self, n_layers: int, n_in: int, n_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(n_layers, n_in, n_out) * 0.02)
        self.bias = nn.Parameter(torch.zeros(n_layers, n_out))

    def forward(self, x):
        return torch.einsum("bli,lio->blo", x, self.weight) + self.bias  # (B, L, n_out)


class GroundingModel(nn.Module):
    """TinyVLM answering where the places a question names are, from its LIRA Queries: at every
    layer l the mean of R^(l) goes through a linear head to two places, each one 1 cm bin per
    axis (x and y), and the L cross entropies are added. The first place is the one asked
    about. The second is the plate, answered for the instruction only, which names both: the
    action stage reads the queries of the instruction, and needs the plate once the cube is
    lifted (without it, docs/recipe.md: the policy lifts the named cube, then hovers). Our
    choice: PaliGemma writes a place as location tokens of its vocabulary; we keep the
    vocabulary the action stage reads and put the bins in a head that the action stage drops.
    Reading the queries of every layer makes each R^(l) hold the answer, whatever the routing
    reads later."""
    FORMAT = train.VLM_FORMAT + "-training"

    def __init__(self, cfg: LiraConfig):
        super().__init__()
        self.cfg, self.vlm = cfg, lira.TinyVLM(cfg)
        self.head = LayerwiseLinear(cfg.layers, cfg.width, 4 * BINS)
        self.apply(lira.init_weights)

    def logits(self, batch):
        """(B, L, 2, 2, BINS): every layer's answer, the place asked about, then the plate."""
        hidden, _, _ = self.vlm([batch["agentview"], batch["wrist"]], batch["words"])
        pooled = torch.stack([h[:, -self.cfg.queries:].mean(1) for h in hidden[1:]], 1)  # (B,L,D)
        return self.head(pooled).unflatten(-1, (2, 2, BINS))  # (B, L, 2, 2, BINS)

    def places(self, batch) -> torch.Tensor:
        """(B, L, 2, 2) m: every layer's two answers as places on the table."""
        return torch.from_numpy(bin_centres(self.logits(batch).argmax(-1).cpu().numpy()))

    def forward(self, batch):
        logits = self.logits(batch)  # (B, L, 2, 2, BINS)
        B, L = logits.shape[:2]
        ce = lambda lg, t: nn.functional.cross_entropy(  # (B, L): the two axes' mean, per layer
            lg.flatten(0, 2), t[:, None].expand(B, L, 2).flatten(), reduction="none").view(
            B, L, 2).mean(2)
        asked, plate = ce(logits[:, :, 0], batch["targets"]), ce(logits[:, :, 1], batch["plate"])
        mask = batch["names_plate"].float()[:, None]  # (B, 1): the plate, for the instruction
        loss = (asked + mask * plate).mean(0).sum()  # one cross entropy per layer, added
        return loss, {"loss": loss.item()}


@torch.no_grad()
def question_accuracy(model: GroundingModel, demos: dict, n: int, seed: int, device) -> dict:
    """Held-out answers per question type, n questions (n / 3 of each) on frames of held-out
    scenes, read per layer: the median error of the answered place (cm), the share
    within 1 cm and, for "instruction" and "cube", the share answered nearer another cube
    (wrong_cube). prior_cm: the median error of always answering the table's centre."""
    model.eval()
    rng = np.random.default_rng([seed, 31337])
    frames = rng.integers(int(demos["lengths"].sum()), size=n)
    kinds = [QUESTION_TYPES[j % len(QUESTION_TYPES)] for j in range(n)]
    qs = frame_questions(demos, frames, rng, kinds)
    data, answers = QuestionSet(demos, model.cfg), []
    for b in range(0, n, 100):
        batch = {k: v.to(device) for k, v in data.batch((frames[b:b + 100], qs[b:b + 100])).items()}
        answers.append(model.places(batch).cpu().numpy())  # (b, L, 2, 2) m
    model.train()
    pred, plate_pred = np.concatenate(answers).transpose(2, 0, 1, 3)  # (n, L, 2) m each
    truth = np.stack([a for _, _, a in qs])  # (n, 2)
    err = np.linalg.norm(pred - truth[:, None], axis=-1) * 100  # (n, L) cm
    cubes = demos["cubes"][frames].reshape(n, 3, 3)[..., :2]  # (n, 3, 2)
    nearest = np.linalg.norm(pred[:, :, None] - cubes[:, None], axis=-1).argmin(-1)  # (n, L)
    own = np.linalg.norm(cubes - truth[:, None], axis=-1).argmin(-1)  # (n,) the cube asked about
    plate = demos["privileged"][frames, None, 3:5]  # (n, 1, 2)
    plate_err = np.linalg.norm(plate_pred - plate, axis=-1) * 100  # (n, L) cm
    table = {}
    for kind in QUESTION_TYPES:
        rows = np.array([k == kind for k, _, _ in qs])
        table[kind] = {"n": int(rows.sum()), "prior_cm": float(np.median(np.linalg.norm(
            truth[rows], axis=1)) * 100), "layers": [
            {"median_cm": float(np.median(err[rows, l])),
             "within_1cm": float((err[rows, l] <= 1).mean()),
             **({"wrong_cube": float((nearest[rows, l] != own[rows]).mean())}
                if kind != "plate" else {}),
             **({"plate_cm": float(np.median(plate_err[rows, l]))} if kind == "instruction"
                else {})}
            for l in range(err.shape[1])]}
    return table


def format_answers(acc: dict) -> str:
    lines = []
    for kind, t in acc.items():
        cells = "  ".join(f"{l}: {m['median_cm']:.1f} cm" + (f", {m['wrong_cube']:.0%} wrong"
                                                             if "wrong_cube" in m else "")
                          + (f", plate {m['plate_cm']:.1f} cm" if "plate_cm" in m else "")
                          for l, m in enumerate(t["layers"]))
        lines.append(f"  {kind:<12} n={t['n']:<4} prior {t['prior_cm']:.1f} cm   {cells}")
    return "\n".join(lines)


@torch.no_grad()
def layer_probe(policy: LiraPolicy, sim_cfg, device, n: int = 400) -> dict:
    """What each depth holds: per VLM layer, a ridge probe (ridge_probe) from its LIRA Query
    features, the mean over the M queries, to the named cube's xy, on the first frames of n
    scenes whose seeds no demo or evaluation uses, before the policy acts."""
    obs, xy, cubes, named = probe_scenes(sim_cfg, n)
    policy.eval()
    feats = torch.cat([policy.features(lira.observation_batch(obs[b:b + 100], device))[1]
                       .mean(2).cpu() for b in range(0, n, 100)])  # (n, L, D)
    return ridge_probe(feats, xy, cubes, named, 3 * n // 4)


def probe_scenes(sim_cfg, n: int, steps_done: int = 0) -> tuple:
    """(observations, xy (k, 2) of env.target, cubes (k, 3, 2), the target's colour index (k,))
    of probe scenes VQA_SEED + VQA_PROBE + j, j < n: their first frames, or the frame where the
    expert has just done steps_done steps (k <= n: the scenes where it has)."""
    env, rows = sim.PickPlaceEnv(sim_cfg), []
    for j in range(n):
        o, info = env.reset(seed=sim.VQA_SEED + sim.VQA_PROBE + j)
        while info["steps_done"] < steps_done and env.t < sim_cfg.step_limit:
            o, *_, info = env.step(sim.expert_action(env))
        if info["steps_done"] == steps_done:
            rows.append((o, info["privileged"][:2], sim.COLORS.index(env.target),
                         np.stack([p[:2] for p in env.cube_positions().values()])))  # (3, 2)
    env.close()
    obs, xy, named, cubes = zip(*rows)
    return list(obs), np.stack(xy), np.stack(cubes), np.array(named)


def ridge_probe(feats, xy, cubes, named, fit: int) -> dict:
    """Per layer l, ridge regression (lambda 1, standardised features) of xy (n, 2) from
    feats[:, l] (n, L, D), fitted on the first `fit` rows and tested on the rest: {"frames",
    "layers": [{"median_cm", "wrong_cube": share whose estimate is nearer another of the
    cubes (n, 3, 2) than the named one}], "mean_cm": the error of always guessing the mean}."""
    feats, y = torch.as_tensor(feats).double(), torch.as_tensor(xy).double()
    out = {"frames": len(y) - fit, "layers": [],
           "mean_cm": float((y[fit:] - y[:fit].mean(0)).norm(dim=1).median() * 100)}
    for l in range(feats.shape[1]):
        x = feats[:, l]
        x = (x - x[:fit].mean(0)) / (x[:fit].std(0) + 1e-6)
        x = torch.cat([x, torch.ones(len(x), 1, dtype=x.dtype)], 1)  # (n, D+1)
        w = torch.linalg.solve(x[:fit].T @ x[:fit] + torch.eye(x.shape[1], dtype=x.dtype),
                               x[:fit].T @ y[:fit])  # (D+1, 2)
        pred = (x[fit:] @ w).numpy()  # (n - fit, 2)
        nearest = np.linalg.norm(cubes[fit:] - pred[:, None], axis=-1).argmin(1)
        out["layers"].append({"median_cm": float(np.median(np.linalg.norm(
            pred - y[fit:].numpy(), axis=1)) * 100), "wrong_cube": float(
            (nearest != named[fit:]).mean())})
    return out


def format_probe(p: dict) -> str:
    cells = "  ".join(f"{l}: {m['median_cm']:.1f} cm, {m['wrong_cube']:.0%} wrong"
                      for l, m in enumerate(p["layers"]))
    return (f"[probe] named cube from each VLM layer's LIRA Queries (ridge, {p['frames']} "
            f"held-out first frames; the mean is off by {p['mean_cm']:.1f} cm): {cells}")


def pretrain(cfg: LiraConfig, tcfg: TrainConfig, pcfg: PretrainConfig, resume: bool) -> int:
    """Grounding questions on sim.VQA_SEED scenes -> OUT/vlm.pt
    (the VLM's weights in float16, LIRA Queries included, its config, its held-out answers
    and the per-layer probe) and OUT/vqa.json."""
    if tcfg.threads:
        torch.set_num_threads(tcfg.threads)
    with plumbing.claim_folder(tcfg.out):
        device = plumbing.pick_device(tcfg.device)
        step_cfg = replace(tcfg, steps=pcfg.vqa_steps, lr=pcfg.vqa_lr, batch_size=pcfg.vqa_batch,
                           procs=1)  # QuestionSet is not shared out over processes
        ckpt, state = os.path.join(tcfg.out, "checkpoint.pt"), None
        torch.manual_seed(tcfg.seed)
        model = GroundingModel(cfg)
        if resume:
            state = lira.read_checkpoint(ckpt, fmt=GroundingModel.FORMAT)
            was = state["train_config"]
            if (state["config"] != asdict(cfg) or was["seed"] != tcfg.seed
                    or was.get("task", "pick-place") != tcfg.task):
                raise ValueError(f"{ckpt} was pretrained with other model flags, --seed or "
                                 f"--task: resume it with those")
            if pcfg.vqa_steps <= int(state["step"]):
                raise ValueError(f"--vqa-steps {pcfg.vqa_steps}: {ckpt} has trained "
                                 f"{int(state['step'])} steps already; give more to continue it")
            model.load_state_dict(state["state_dict"])
        sim_cfg = train.sim_config(cfg, tcfg)  # --task two-step: its scenes and instructions
        scenes = sim.cached_demos(pcfg.vqa_scenes, sim.VQA_SEED, sim_cfg,
                                  tcfg.demo_noise, tcfg.workers, tcfg.cache,
                                  plumbing.Progress("scenes", pcfg.vqa_scenes, tcfg.log_every), log)
        held = sim.cached_demos(max(10, pcfg.vqa_eval // 20), sim.VQA_SEED + sim.VQA_HELD_OUT,
                                sim_cfg, tcfg.demo_noise, tcfg.workers, tcfg.cache, None, log)
        log(f"[pretrain] {int(scenes['lengths'].sum())} frames of {len(scenes['lengths'])} "
            f"scenes; VLM {lira.count_parameters(model.vlm):,} parameters, L={cfg.layers}")
        t0 = time.perf_counter()
        history = train.train(model.to(device), QuestionSet(scenes, cfg), cfg, step_cfg, device,
                        tcfg.out, state)
        acc = question_accuracy(model, held, pcfg.vqa_eval, tcfg.seed, device)
        log("[pretrain] held-out answers per question type, the median error of each layer's "
            "answer (and how often nearer another cube):\n" + format_answers(acc))
        probe_policy = LiraPolicy(cfg).to(device)
        probe_policy.vlm.load_state_dict(model.vlm.state_dict())
        probe = layer_probe(probe_policy, sim_cfg, device, 400)
        log(format_probe(probe))
        weights = {k: v.half() for k, v in model.vlm.state_dict().items()}  # LIRA Queries included
        head = {k: v.half() for k, v in model.head.state_dict().items()}  # the answers' head
        plumbing.save_atomic({"format": train.VLM_FORMAT, "config": asdict(cfg), "state_dict": weights,
                     "head": head, "accuracy": acc, "probe": probe,
                     "pretrain_config": asdict(pcfg), "seed": tcfg.seed, "task": tcfg.task},
                    os.path.join(tcfg.out, "vlm.pt"))
        plumbing.write_loss_curve(history, tcfg.out)
        plumbing.write_json({"accuracy": acc, "probe": probe, "pretrain_config": asdict(pcfg),
                          "config": asdict(cfg), "seed": tcfg.seed, "task": tcfg.task,
                          "train_s": time.perf_counter() - t0, "versions": plumbing.versions()},
                         os.path.join(tcfg.out, "vqa.json"))
        log(f"[pretrain] {tcfg.out}/vlm.pt written ({time.perf_counter() - t0:.0f}s of training)")
    return 0



# ---------------------------------------------------------------------------------------------
# The command line
# ---------------------------------------------------------------------------------------------

MODE_FLAGS = {"resume": dict(action="store_true", help="continue OUT/checkpoint.pt, given the "
                             "flags that started it")}
FLAGS = [("common", ("layers", "task", "seed", "out", "resume", "threads", "device", "workers",
                     "cache")),
         ("pretraining (PretrainConfig)", ("vqa_scenes", "vqa_steps", "vqa_batch", "vqa_lr",
                                           "vqa_eval"))]
READS = ("film", "film_words", "words_first", "image_size", "patch_size", "stem_channels", "keypoints",
         "max_words", "width", "heads", "mlp_hidden", "queries", "demo_noise", "weight_decay",
         "warmup", "grad_clip", "ckpt_every", "log_every")  # what pretrain reads through --set


def presets() -> tuple:
    """(LiraConfig, TrainConfig, PretrainConfig) before flags: the tiny VLM (FiLM, the words
    first), into runs/vlm-L4, with the warm-up and the last weights (no average) that made
    docs/tinyvlm-L{4,8}.pt."""
    return (LiraConfig.tiny(), TrainConfig.tiny(out="runs/vlm-L4", warmup=200, ema=0.0),
            PretrainConfig())


def build_parser() -> plumbing.Parser:
    p = plumbing.Parser(prog="pretrain.py", description="\n\n".join(__doc__.split("\n\n")[:2]),
                     formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False,
                     usage="%(prog)s [-h] [--FLAG VALUE ...]")
    plumbing.add_flags(p, FLAGS, MODE_FLAGS, presets())
    p.settable = {n: v for n, v in p.settable.items() if n in READS}
    p._option_string_actions["--set"].help = ("set a field without a flag of its own "
                                              "(repeatable), each by default: " + ", ".join(
        f"{n}={plumbing.show(v).replace(' ', ',')}" for n, v in p.settable.items()))
    return p


def mode_rules(a) -> list:
    return []


def parse(args):
    """(cfg, tcfg, pcfg) from the parsed flags, or ValueError naming the flag to change."""
    try:
        return parse_flags(args)
    except ValueError as e:
        raise plumbing.flag_error(e, args) from None


def parse_flags(args):
    implied = {k: v for k, v in train.TASK_DEFAULTS.get(args.task, {}).items() if k in READS}
    cfg, tcfg, pcfg = plumbing.configs_from_args(args, presets(), implied)  # two-step: FiLM attends
    tcfg = replace(tcfg, out=args.out or train.pretrain_out(tcfg.task, cfg.layers))
    if cfg.max_words < vqa_words():
        raise ValueError(f"max_words={cfg.max_words}: expected at least {vqa_words()} (the "
                         f"longest question)")
    plumbing.check_machine(tcfg)
    return cfg, tcfg, pcfg


def main(argv=None) -> int:
    plumbing.code_commit()
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help (0), or a flag argparse refused (2, said in one line)
        return e.code
    out = args.out or train.pretrain_out(args.task, args.layers or LiraConfig.layers)

    def work():
        cfg, tcfg, pcfg = parse(args)
        return pretrain(cfg, tcfg, pcfg, args.resume)
    return plumbing.exit_code("pretrain.py", work, lambda: plumbing.interrupted_state(out, False))


if __name__ == "__main__":
    sys.exit(main())
