"""plumbing.py: what train.py, pretrain.py and study.py share, none of it the method: config
range checks, the flag generator and --set, one-line errors and exit codes, signals, progress
lines, run-folder locks, atomic writes, and what a result was made by (the code commit,
versions). It imports sim (its locks and atomic file writes) and torch, never lira or train.
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import datetime
import errno
import functools
import glob
import json
import math
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import weakref
from dataclasses import field, fields, replace

import numpy as np
import torch

import sim

REPO = os.path.dirname(os.path.abspath(__file__))  # where the committed files (docs/) live


class TrainingFailed(RuntimeError):
    """A run that started correctly but cannot go on (a non-finite loss): exit code 1."""


def check_ranges(config):
    """ValueError naming the first field of config whose type, range or value (its metadata:
    low, high, choices) is wrong, as "name=value: expected ..." (flag_error names the flag)."""
    for f in fields(config):
        v, low, choices = getattr(config, f.name), f.metadata["low"], f.metadata.get("choices")
        kind = {"int": "an integer", "float": "a number"}.get(f.type)
        if f.type == "int" and (isinstance(v, bool) or not isinstance(v, int)):
            raise ValueError(f"{f.name}={v!r}: expected an integer")
        if f.type == "float" and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not math.isfinite(v)):
            raise ValueError(f"{f.name}={v!r}: expected a finite number")
        if choices and v not in choices:
            raise ValueError(f"{f.name}={v!r}: expected one of {', '.join(choices)}")
        high = f.metadata["high"]() if callable(f.metadata["high"]) else f.metadata["high"]
        if (low is not None and v < low) or (high is not None and v > high):
            raise ValueError(f"{f.name}={v}: expected {kind} in [{low}, {high}]"
                             if high is not None else f"{f.name}={v}: expected {kind} >= {low}")


def flag_error(e: ValueError, args) -> ValueError:
    """A config's "name=value: ..." message as the command line spells it: "--name value: ..."
    for a field with a flag of its own, "--set name=value: ..." for the others."""
    head, sep, rest = str(e).partition(": ")
    name, eq, value = head.partition("=")
    if not (sep and eq and name.isidentifier()):
        return e
    value = value.strip("'")
    own = name in vars(args) and name not in getattr(args, "_settable", ())
    return ValueError((f"--{name.replace('_', '-')} {value}" if own else f"--set {name}={value}")
                      + ": " + rest)


def show(value) -> str:
    """A value as a command line spells it."""
    if isinstance(value, tuple):
        return " ".join(map(str, value)) or "none"
    return "''" if value == "" else str(value)


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2), and --set NAME=VALUE for the config fields
    without a flag of their own: parsed by the type of the field's default, then set on the
    namespace as if it had a flag (an unset field stays None: the preset's value)."""
    settable: dict = {}

    def error(self, message):
        """argparse's refusals in the configs' phrasing: "--flag value: expected ..."."""
        m = re.fullmatch(r"argument (\S+): invalid choice: '(.*)' \(choose from (.*)\)", message)
        if m:
            message = f"{m[1]} {m[2]}: expected one of {m[3].replace(chr(39), '')}"
        m = re.fullmatch(r"argument (\S+): invalid (int|float) value: '(.*)'", message)
        if m:
            message = f"{m[1]} {m[3]}: expected {'an integer' if m[2] == 'int' else 'a number'}"
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")

    def parse_args(self, args=None, namespace=None):
        ns = super().parse_args(args, namespace)
        for item in ns.__dict__.pop("set", None) or ():
            name, _, text = item.partition("=")
            if name not in self.settable:
                self.error(f"--set {item}: expected NAME=VALUE, NAME one of "
                           f"{' '.join(self.settable)} (the others have their own flags)")
            default = self.settable[name]
            try:
                if isinstance(default, bool):
                    value = {"true": True, "false": False}[text.lower()]
                elif isinstance(default, tuple):
                    value = () if text == "none" else tuple(int(t) for t in text.split(","))
                else:
                    value = type(default)(text)
            except (KeyError, ValueError):
                kind = {bool: "true or false", int: "an integer", float: "a number",
                        tuple: "integers as 16,32, or none"}.get(type(default), "a string")
                self.error(f"--set {item}: expected {kind}, e.g. "
                           f"{name}={show(default).replace(' ', ',')}")
            setattr(ns, name, value)
        ns._settable = tuple(self.settable)  # flag_error: these fields are set with --set
        return ns


def add_flags(parser: Parser, groups: list, mode_flags: dict, presets: tuple, skip=()):
    """A flag for each name of groups [(title, names)]: a mode flag, or a field of the preset
    dataclasses (underscores -> dashes; help from the field's metadata, with the value it has
    in the preset); an unset flag parses to None. Every other field: --set NAME=VALUE."""
    values = {f.name: (f, getattr(p, f.name)) for p in presets for f in fields(p)}
    for title, names in groups:
        group = parser.add_argument_group(title)
        for name in names:
            flag = "--" + name.replace("_", "-")
            if name in mode_flags:
                group.add_argument(flag, dest=name, **mode_flags[name])
                continue
            f, value = values[name]
            text = f"{f.metadata['help']} (default {show(value)})".replace("%", "%%")
            if isinstance(value, bool):
                group.add_argument(flag, action=argparse.BooleanOptionalAction, help=text)
            elif f.metadata.get("choices"):
                group.add_argument(flag, choices=f.metadata["choices"], help=text)
            else:
                group.add_argument(flag, type=type(value), metavar=type(value).__name__.upper(),
                                   help=text)
    own = {n for _, names in groups for n in names}
    parser.settable = {n: v for n, (_, v) in values.items() if n not in own and n not in skip}
    parser.add_argument_group("every other field").add_argument(
        "--set", action="append", metavar="NAME=VALUE", help="set a config field without a "
        "flag of its own (repeatable; a tuple as 16,32 or none), each by default: " + ", ".join(
            f"{n}={show(v).replace(' ', ',')}" for n, v in parser.settable.items()))


def refuse_ignored(args, rules: list):
    """ValueError naming the flags given that the first rule which holds says are not read."""
    given = {k for k, v in vars(args).items() if v is not None and v is not False
             and not k.startswith("_")}
    for holds, unread, why in rules:
        if holds and given & set(unread):
            own = lambda k: k not in getattr(args, "_settable", ())  # else set with --set
            flags = " ".join("--" + k.replace("_", "-") if own(k) else f"--set {k}"
                             for k in sorted(given & set(unread)))
            raise ValueError(f"{flags} would be ignored: {why}")


def configs_from_args(args, presets: tuple, implied: dict = None):
    """The preset dataclasses (e.g. LiraConfig.tiny(), TrainConfig.tiny()) with the flags given,
    and implied's values (a task's own defaults) for fields that no flag gives; a value a config
    refuses is reported by its flag (flag_error)."""
    implied = implied or {}
    value = lambda k: implied.get(k) if getattr(args, k, None) is None else getattr(args, k)
    try:
        return tuple(replace(p, **{f.name: value(f.name) for f in fields(p)
                                   if value(f.name) is not None}) for p in presets)
    except ValueError as e:
        raise flag_error(e, args) from None


def pick_device(name: str):
    if name != "auto":
        return torch.device(name)
    if torch.cuda.is_available():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    mps = getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()
    return torch.device("mps" if mps else "cpu")


def check_machine(tcfg, cache: bool = True):
    """Refuse, before any work, a device this machine lacks and an --out (and with cache a
    --cache) that cannot be created or written."""
    cuda = [f"cuda:{k}" for k in range(torch.cuda.device_count())]
    mps = getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()
    here = ["auto", "cpu", *(["cuda", *cuda] if cuda else []), *(["mps"] if mps else [])]
    if tcfg.device not in here:
        raise ValueError(f"device={tcfg.device!r}: expected one of {', '.join(here)} here")
    for flag, path in [("--out", tcfg.out)] + [("--cache", tcfg.cache)] * cache:
        probe = os.path.abspath(path)
        while not os.path.exists(probe):
            probe = os.path.dirname(probe)
        if not os.path.isdir(probe):
            raise NotADirectoryError(f"{flag} {path}: {probe} is a file, expected a directory")
        if not os.access(probe, os.W_OK):
            raise ValueError(f"{flag} {path}: {probe} is not writable")
        try:  # what the OS refuses that os.access allows (/proc, a read-only mount)
            os.rmdir(tempfile.mkdtemp(dir=probe, prefix=".lira-probe-"))
        except OSError as e:
            raise ValueError(f"{flag} {path}: cannot create a folder in {probe} "
                             f"({e.strerror or e})") from None


# --- Data-parallel training: ranks 1.. are helper processes of the run's own (rank 0) ---------

def procs_for(tcfg, device) -> int:
    """The processes a run trains in: tcfg.procs, or (0) min(2, --threads or the cores) on a
    CPU, 1 on a GPU, lowered to a divisor of the batch (TrainConfig refuses a --procs that is
    not one)."""
    if tcfg.procs:
        return tcfg.procs
    n = min(2, tcfg.threads or os.cpu_count() or 1) if device.type == "cpu" else 1
    return max(k for k in range(1, n + 1) if tcfg.batch_size % k == 0)


@contextlib.contextmanager
def ranks(world: int, helper, args: tuple, threads: int):
    """A data-parallel group of world processes for the block: this one is rank 0 (at threads
    torch threads meanwhile), ranks 1.. run helper(*args) at one thread each in fresh processes
    (spawn: nothing of this one's state but args), silent: rank 0 reports for the run. On
    leaving, a helper waiting in my_share() is told to stop; if one died, TrainingFailed."""
    if world == 1:
        yield
        return
    shm = "/dev/shm" if os.path.isdir("/dev/shm") else None  # memory, not disk, where there is one
    folder = tempfile.mkdtemp(prefix="lira-ranks-", dir=shm)
    store = os.path.join(folder, "store")  # the rendezvous file; the gradients' slots beside it
    ctx, before = torch.multiprocessing.get_context("spawn"), torch.get_num_threads()
    pipes = [ctx.Pipe() for _ in range(1, world)]  # _barrier's: rank 0's end, the helper's end
    helpers = [ctx.Process(target=_rank, args=(rank, world, store, pipes[rank - 1][1], helper,
                                               args), daemon=True) for rank in range(1, world)]
    for h, (_, theirs) in zip(helpers, pipes):
        h.start()
        theirs.close()  # only the helper holds it now: its end closes when it dies (EOFError)
    finished = False
    try:
        _join(0, world, store, [mine for mine, _ in pipes])
        torch.set_num_threads(threads)
        yield
        torch.distributed.broadcast_object_list([None])  # my_share(): no more work
        finished = True
    except (RuntimeError, EOFError, BrokenPipeError):  # the group broke: one line if one died
        time.sleep(0.5)  # its exit code lands a moment after its sockets close
        if dead := [(k + 1, h.exitcode) for k, h in enumerate(helpers) if h.exitcode is not None]:
            raise TrainingFailed(f"data-parallel process {dead[0][0]} of {world} stopped (exit "
                                 f"code {dead[0][1]}); --procs 1 trains in one process") from None
        raise
    finally:
        torch.set_num_threads(before)
        for h in helpers:
            h.join(timeout=30) if finished else h.terminate()
        for mine, _ in pipes:
            mine.close()
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
        _SLOTS.clear()
        shutil.rmtree(folder, ignore_errors=True)
    if bad := [h.exitcode for h in helpers if h.exitcode]:
        raise TrainingFailed(f"a data-parallel process ended with exit code {bad[0]}")


def _join(rank: int, world: int, store: str, pipes: list):
    torch.distributed.init_process_group("gloo", init_method=f"file://{store}", rank=rank,
                                         world_size=world, timeout=datetime.timedelta(hours=2))
    _SLOTS.update(folder=os.path.dirname(store), pipes=pipes)


def _rank(rank, world, store, pipe, helper, args):
    torch.set_num_threads(1)
    sys.stdout = sys.stderr = open(os.devnull, "w")
    try:
        _join(rank, world, store, [pipe])
        helper(*args)
    except BaseException:  # noqa: BLE001 (rank 0 sees the group break and says what happened)
        os._exit(1)
    torch.distributed.destroy_process_group()


def rank_and_world() -> tuple:
    """(this process's rank, the group's size), (0, 1) without a group."""
    if not torch.distributed.is_initialized():
        return 0, 1
    return torch.distributed.get_rank(), torch.distributed.get_world_size()


def share_out(items: list) -> list:
    """Rank 0: sends the helpers their shares of items (rank k: items[k::world]); returns its own."""
    torch.distributed.broadcast_object_list([items])
    return items[::torch.distributed.get_world_size()]


def my_share():
    """A helper: its share of the next share_out's items, or None when rank 0 leaves ranks()."""
    box = [None]
    torch.distributed.broadcast_object_list(box)
    rank, world = rank_and_world()
    return None if box[0] is None else box[0][rank::world]


def hand_back(result: list):
    """A helper: its results of my_share's items, to rank 0's collect()."""
    torch.distributed.gather_object(result)


def collect() -> list:
    """Rank 0: the helpers' hand_back results, joined."""
    results = [None] * torch.distributed.get_world_size()
    torch.distributed.gather_object([], results)
    return [r for part in results[1:] for r in part]


_TRAINED = weakref.WeakKeyDictionary()  # an optimizer -> its parameters in its module's order


def trained(module, opt) -> list:
    """opt's parameters in module's order (clip_grad_norm_ sums their norms in that order, so
    the floats are those of clip_grad_norm_(module.parameters())), found once per optimizer."""
    if opt not in _TRAINED:
        mine = {id(p) for group in opt.param_groups for p in group["params"]}
        _TRAINED[opt] = [p for p in module.parameters() if id(p) in mine]
    return _TRAINED[opt]


def zeroed_grads(params: list) -> torch.Tensor:
    """One buffer (n + 1,) of zeros: the n gradients of params (each p.grad a view of it, which
    backward adds into) and a last slot for the loss, so that summing and averaging them over
    the processes is one operation, not one a parameter."""
    flat = params[0].grad._base if params[0].grad is not None else None
    if flat is None or any(p.grad is None or p.grad._base is not flat for p in params):
        flat = torch.zeros(sum(p.numel() for p in params) + 1, device=params[0].device)
        for p, g in zip(params, flat[:-1].split([p.numel() for p in params])):
            p.grad = g.view_as(p)
    return flat.zero_()


def average_over_ranks(flat: torch.Tensor) -> torch.Tensor:
    """Data-parallel: flat (zeroed_grads: each process's gradients and loss, its share's mean)
    replaced in place by its mean over the processes, which is the global batch's mean;
    without a group, flat as it is. On a CPU the sum goes through shared memory
    (_sum_in_slots), elsewhere through one all-reduce: the same floats for two processes."""
    if not torch.distributed.is_initialized():
        return flat
    if flat.device.type == "cpu" and "folder" in _SLOTS:
        _sum_in_slots(flat)
    else:
        torch.distributed.all_reduce(flat)
    return flat.div_(torch.distributed.get_world_size())


_SLOTS = {}  # this process's group: its folder and pipes, then the shared slots, the next index


def _sum_in_slots(flat: torch.Tensor) -> torch.Tensor:
    """flat (n,) replaced by its sum over the ranks, through a file in shared memory: each rank
    writes its row of a slot, one barrier, each adds the rows in rank order, so every rank gets
    the same floats. Two slots alternate: a rank writing the next step's row cannot overwrite one
    that another still reads (it passed the barrier after that rank's read). Faster here than
    gloo's all-reduce of the same floats over loopback (docs/recipe.md, Time)."""
    rank, world = rank_and_world()
    n = flat.numel()
    if _SLOTS.get("n") != n:
        path = os.path.join(_SLOTS["folder"], f"grads-{n}")
        if rank == 0:
            with open(path, "wb") as f:
                f.truncate(2 * world * n * 4)  # float32 zeros
        torch.distributed.barrier()
        slots = torch.from_file(path, shared=True, size=2 * world * n).view(2, world, n)
        _SLOTS.update(n=n, slots=slots, next=0)
    slot = _SLOTS["slots"][_SLOTS["next"]]  # (world, n)
    _SLOTS["next"] ^= 1
    slot[rank].copy_(flat)
    _barrier()
    flat.copy_(slot[0])
    for row in slot[1:]:
        flat += row
    return flat


def _barrier():
    """Every rank reaches this line before any goes on: each helper sends rank 0 a byte over its
    pipe, rank 0 answers them all once it has them. A tenth of gloo's barrier's time here (a
    millisecond), and a process that died closes its end of the pipe: EOFError, not a hang."""
    if rank_and_world()[0]:
        _SLOTS["pipes"][0].send_bytes(b"")
        _SLOTS["pipes"][0].recv_bytes()
        return
    for pipe in _SLOTS["pipes"]:
        pipe.recv_bytes()
    for pipe in _SLOTS["pipes"]:
        pipe.send_bytes(b"")


class Terminated(KeyboardInterrupt):
    """SIGTERM (a scheduler, `timeout`, `kill`): handled as Ctrl-C is, with exit code 143."""


def _terminate(signum, frame):
    raise Terminated()


def exit_code(prog: str, work, interrupted) -> int:
    """work()'s exit code: 0 done; 1 the run failed (a non-finite loss, a write that failed);
    2 bad input, refused before any expensive work; 130 Ctrl-C and 143 SIGTERM, finished work
    kept, and interrupted() says what is left. Every failure is one line on stderr."""
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        return work()
    except (ValueError, FileNotFoundError, NotADirectoryError, FileExistsError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except TrainingFailed as e:
        print(f"{prog}: failed: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # a full disk, a folder removed mid-run, ...
        full = "; the disk is full: free some space" if e.errno == errno.ENOSPC else ""
        what = e.strerror if e.errno else str(e)
        where = f" ({e.filename})" if e.filename else ""
        print(f"{prog}: failed: {what}{where}{full}; {interrupted()}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:
        word, code = ("terminated", 143) if isinstance(e, Terminated) else ("interrupted", 130)
        print(f"\n{prog}: {word}; {interrupted()}", file=sys.stderr)
        return code
    finally:
        signal.signal(signal.SIGTERM, previous)


def log(msg: str):
    print(msg, flush=True)


class Progress:
    """Prints 'phase k/n ... ETA' at most every `every` seconds (and at the end)."""

    def __init__(self, phase: str, total: int, every: float):
        self.phase, self.total, self.every = phase, total, every
        self.t0 = self.last = time.perf_counter()

    def __call__(self, done: int, total: int = None, extra: str = ""):
        total, now = total or self.total, time.perf_counter()
        if now - self.last < self.every and done < total:
            return
        self.last, rate = now, done / max(now - self.t0, 1e-9)
        eta = (total - done) / rate if rate > 0 else float("nan")
        log(f"[{self.phase}] {done}/{total} {extra} elapsed {now - self.t0:.0f}s ETA {eta:.0f}s")


@contextlib.contextmanager
def claim_folder(path: str):
    """Hold an OS lock on path/.lock while a run writes into path: a second run into it is
    refused; the lock dies with its process, however it ends."""
    os.makedirs(path, exist_ok=True)
    lock = sim.try_lock(os.path.join(path, ".lock"))
    if lock is None:
        raise ValueError(f"--out {path} is in use by another lira run: wait for it to finish "
                         f"or choose another --out")
    try:
        yield
    finally:
        lock.release()


def save_atomic(payload: dict, path: str):
    """torch.save through sim.write_atomic: a temp file, then a rename (a crash loses nothing)."""
    sim.write_atomic(path, lambda tmp: torch.save(payload, tmp), "the checkpoint")


def write_json(obj, path):
    """JSON through sim.write_atomic (NaN is not JSON: it fails loudly, before any write)."""
    text = json.dumps(obj, indent=1, allow_nan=False)

    def write(tmp):
        with open(tmp, "w") as f:
            f.write(text)
    sim.write_atomic(path, write, "the results")


def write_loss_curve(history, out: str):
    """loss.csv: every step's loss and learning rate."""
    with open(os.path.join(out, "loss.csv"), "w", newline="") as f:
        csv.writer(f).writerows([("step", "loss", "lr"), *history])


@functools.lru_cache(maxsize=None)
def code_commit() -> str:
    """The git commit of this checkout ("+dirty" with uncommitted changes to tracked files),
    or "unknown" outside a git checkout: what a run's results were produced by. Read once, when
    main() starts, so that a commit made while the run goes on is not taken for its code."""
    try:
        head = subprocess.run(["git", "describe", "--always", "--abbrev=40", "--dirty=+dirty",
                               "--exclude=*"], cwd=os.path.dirname(os.path.abspath(__file__)),
                              capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head.stdout.strip() if head.returncode == 0 else "unknown"


def versions() -> dict:
    import mujoco
    return {"commit": code_commit(), "python": platform.python_version(),
            "torch": torch.__version__, "mujoco": mujoco.__version__, "numpy": np.__version__,
            "platform": platform.platform()}


def opt(default, help: str, group: str = "training", low=None, high=None, choices=None):
    """A config field (TrainConfig's, pretrain.py's): its --help line, its flag group, its
    allowed range or values."""
    return field(default=default, metadata={"help": help, "group": group, "low": low,
                                            "high": high, "choices": choices})


def interrupted_state(out: str, eval_only: bool) -> str:
    """What an interrupted run left behind, said truthfully."""
    if eval_only:
        return "no results were written (metrics.json comes last); run the command again"
    found = sorted(glob.glob(os.path.join(glob.escape(out), "**", "checkpoint.pt"), recursive=True))
    if not found:
        return "no checkpoint had been written yet; run the command again"
    return f"the last complete checkpoint is intact ({', '.join(found)}); add --resume to continue"
