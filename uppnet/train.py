"""``uppnet-train``: train UPPNet on KITTI-UPP pairs, and evaluate a checkpoint on an index.

    uppnet-train --config configs/train_default.toml [--out DIR] [--resume] [--steps N] [--threads N]
    uppnet-train evaluate --checkpoint CKPT --index PAIRS [--limit N] [--json OUT] [--threads N]

Training: Adam on L = L_s + lambda_g L_g + lambda_p L_p (``model.training_losses``), one augmented
pair per step and process. Under ``torchrun --nproc_per_node=K`` (RANK / WORLD_SIZE set) the model
is wrapped in DistributedDataParallel (gloo, CPU), each process trains on its shard of the pairs
and the gradients are averaged, so one step sees K pairs; only rank 0 writes files.

Every ``checkpoint_every`` steps and/or ``checkpoint_interval_s`` seconds, and after the last step
(``steps``, or the first step past ``time_limit_s``), a checkpoint (model, optimiser, step, configs,
every rank's RNG states) is written atomically to ``out_dir``; ``--resume`` continues from the
newest one, and because the sample of a step depends only on (seed, step), the resumed run computes
the same losses an uninterrupted run would. Every ``validate_every`` steps and/or
``validate_interval_s`` seconds, ``val_pairs`` pairs spread over the val split are registered with
the reference pipeline (model.eval(), no grad) and RR / RE / TE / IR are logged.
``out_dir/metrics.csv`` has one row per step.
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import os
import random
import resource
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from uppnet.checkpoint import (
    capture_rng_state,
    checkpoint_model_config,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    load_initial_weights,
    load_model_from_checkpoint,
    prune_checkpoints,
    release_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from uppnet.data.pairs import load_pairs
from uppnet.dataset import PairDataset, step_loader
from uppnet.evaluate import (RECALL_COLUMNS, EvaluationSummary, evaluate_records, format_summary,
                             summarize)
from uppnet.model import UPPNet
from uppnet.train_config import SupervisionConfig, TrainConfig, load_train_config
from uppnet_runtime.atomic import atomic_path
from uppnet_runtime.io import portable_path
from uppnet_runtime.errors import UppnetError

LOSS_TERMS = ("total", "submap", "super_point", "point")
VAL_COLUMNS = ("val_pairs", "val_rr", "val_re", "val_te", "val_ir",
               *(f"val_{name}" for name in RECALL_COLUMNS))
METRICS_COLUMNS = ("step", "time_s", "data_s", "step_s", *LOSS_TERMS, "lr", "grad_norm",
                   "skipped", "max_rss_mb", *VAL_COLUMNS)


# distributed context ----------------------------------------------------------------------
@dataclass
class DistributedContext:
    """This process's place in a torchrun job (rank 0 of 1 when not launched by torchrun)."""

    rank: int = 0
    world_size: int = 1
    initialised_here: bool = False
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @classmethod
    def from_environment(cls, device: torch.device = torch.device("cpu")) -> "DistributedContext":
        """Read RANK / WORLD_SIZE (set by torchrun); start a process group (gloo on the CPU,
        nccl when ``device`` is a GPU) when WORLD_SIZE > 1."""
        backend = "nccl" if device.type == "cuda" else "gloo"
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        if world_size <= 1:
            return cls()
        initialised_here = False
        if not dist.is_initialized():
            dist.init_process_group(backend=backend, rank=rank, world_size=world_size)
            initialised_here = True
        return cls(rank=rank, world_size=world_size, initialised_here=initialised_here, device=device)

    def all_gather(self, value) -> list:
        """``value`` of every rank, by rank (a list of one entry when not distributed)."""
        if not self.distributed:
            return [value]
        gathered = [None] * self.world_size
        dist.all_gather_object(gathered, value)
        return gathered

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """The element-wise mean of ``values`` over ranks (returned on the CPU)."""
        if not self.distributed:
            return values.cpu()
        values = values.clone()
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
        return (values / self.world_size).cpu()

    def agree(self, flags: tuple[bool, ...]) -> tuple[bool, ...]:
        """Rank 0's ``flags`` on every rank (decisions that depend on each rank's own clock)."""
        if not self.distributed:
            return tuple(flags)
        values = torch.tensor([int(flag) for flag in flags], dtype=torch.int64, device=self.device)
        dist.broadcast(values, src=0)
        return tuple(bool(v) for v in values.tolist())

    def close(self) -> None:
        if self.initialised_here and dist.is_initialized():
            dist.destroy_process_group()


class LossModule(torch.nn.Module):
    """``forward(sample) -> (total, submap, super_point, point)``: ``model.training_losses`` as a
    module forward, so DistributedDataParallel sees the call (it hooks ``forward`` only)."""

    def __init__(self, model: UPPNet, supervision: SupervisionConfig):
        super().__init__()
        self.model = model
        self.supervision = supervision

    def forward(self, sample) -> tuple[torch.Tensor, ...]:
        terms = self.model.training_losses(sample, self.supervision)
        return tuple(getattr(terms, name) for name in LOSS_TERMS)


# the metrics log --------------------------------------------------------------------------
class MetricsLog:
    """``out_dir/metrics.csv`` (METRICS_COLUMNS). On resume, rows after the resumed step (written
    after the last checkpoint of an interrupted run) are dropped before new rows are appended."""

    def __init__(self, path: Path, resume_step: int | None):
        self.path = path
        kept: list[dict] = []
        if resume_step is not None and path.is_file():
            with open(path, newline="") as handle:
                kept = [row for row in csv.DictReader(handle)
                        if row.get("step", "").isdigit() and int(row["step"]) <= resume_step]
        with atomic_path(path) as temporary, open(temporary, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=METRICS_COLUMNS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(kept)
        self._handle = open(path, "a", newline="")
        self._writer = csv.DictWriter(self._handle, fieldnames=METRICS_COLUMNS, extrasaction="ignore")

    def write(self, row: dict) -> None:
        self._writer.writerow(row)
        self._handle.flush()

    def close(self) -> None:
        self._handle.close()


def read_metrics(path: str | Path) -> list[dict]:
    """The rows of a metrics CSV with numbers parsed (empty cells -> None)."""
    rows = []
    with open(path, newline="") as handle:
        for row in csv.DictReader(handle):
            rows.append({key: (None if value == "" else (int(value) if key in ("step", "skipped", "val_pairs")
                                                         else float(value)))
                         for key, value in row.items()})
    return rows


# training ---------------------------------------------------------------------------------
@dataclass
class TrainingOutcome:
    """What one call of ``run_training`` did: the rows it logged (every rank keeps them), the
    step it reached, the newest checkpoint (None when it wrote none) and whether the time limit
    ended it before ``steps``."""

    rows: list[dict] = field(default_factory=list)
    final_step: int = 0
    last_checkpoint: Path | None = None
    stopped_by_time_limit: bool = False


def resolve_device(name: str, rank: int = 0) -> torch.device:
    """The torch device of ``name`` ("cpu", "cuda", "auto": cuda when available); under torchrun
    each rank takes GPU ``LOCAL_RANK``. Raises UppnetError for cuda without a visible GPU."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if name != "cuda":
        raise UppnetError(f"device must be cpu, cuda or auto, got {name!r}")
    if not torch.cuda.is_available():
        raise UppnetError("device cuda requested but torch sees no GPU (use --device cpu or auto)")
    local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
    return torch.device("cuda", local_rank % torch.cuda.device_count())


def run_training(config: TrainConfig, resume: bool = False) -> TrainingOutcome:
    """Train with ``config``; distributed when launched by torchrun. See the module docstring."""
    device = resolve_device(config.device, int(os.environ.get("RANK", "0")))
    context = DistributedContext.from_environment(device)
    try:
        return _train(config, resume, context, device)
    finally:
        context.close()


def _train(config: TrainConfig, resume: bool, context: DistributedContext,
           device: torch.device = torch.device("cpu")) -> TrainingOutcome:
    torch.set_num_threads(config.num_threads)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    out_dir, existing = _checked_out_dir(config, resume)

    model, optimizer, start_step, elapsed_before = _model_and_optimizer(
        config, resume, existing, context, device)

    dataset = PairDataset(config.train_index, config.model, config.augment, seed=config.seed,
                          rank=context.rank, world_size=context.world_size,
                          supervision=config.supervision)
    val_records = []
    if config.val_index and config.val_pairs > 0 and (
            config.validate_every > 0 or config.validate_interval_s > 0 or config.validate_at_end):
        val_records = spread_selection(load_pairs(config.val_index), config.val_pairs)

    loss_module = LossModule(model, config.supervision)
    trainer = (DistributedDataParallel(loss_module, find_unused_parameters=config.find_unused_parameters,
                                       device_ids=[device] if device.type == "cuda" else None)
               if context.distributed else loss_module)
    model.train()

    outcome = TrainingOutcome(final_step=start_step)
    if start_step >= config.steps:
        if context.is_main:
            print(f"uppnet-train: already at step {start_step} of {config.steps}; nothing to do")
        return outcome

    metrics_log = None
    if context.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "train_config.toml").write_text(config.to_toml())
        metrics_log = MetricsLog(out_dir / config.log.metrics_csv, start_step if resume else None)
    bar = tqdm(total=config.steps, initial=start_step, desc="train", dynamic_ncols=True,
               mininterval=config.log.progress_interval_s,
               disable=not (context.is_main and config.log.progress_bar))
    session_start = time.perf_counter()
    schedule = Schedule(config, session_start)
    loader = step_loader(dataset, start_step, config.steps, config.num_workers,
                         config.prefetch_factor, config.seed + context.rank)
    samples = iter(loader)
    try:
        for step in range(start_step, config.steps):
            waited = time.perf_counter()
            sample = next(samples).to_torch(device)
            row = _train_step(step, config, sample, trainer, model, optimizer, context)
            row["data_s"] = time.perf_counter() - waited - row["step_s"]
            completed = step + 1
            row["time_s"] = elapsed_before + time.perf_counter() - session_start
            validate_now, checkpoint_now, stop_now = context.agree(schedule.decide(completed))
            if val_records and validate_now:
                row.update(_validation_columns(model, val_records, config, context, completed))
                schedule.validated()
            outcome.rows.append(row)
            outcome.final_step = completed
            if metrics_log is not None:
                metrics_log.write(row)
            bar.update(1)
            bar.set_postfix({name: f"{row[name]:.4f}" for name in LOSS_TERMS}, refresh=False)
            if context.is_main and config.log.print_every and completed % config.log.print_every == 0:
                tqdm.write(_progress_line(row, config.steps))
            if checkpoint_now:
                path = _checkpoint(out_dir, completed, model, optimizer, config, context,
                                   row["time_s"])
                schedule.checkpointed()
                outcome.last_checkpoint = path or outcome.last_checkpoint
            if stop_now:
                outcome.stopped_by_time_limit = completed < config.steps
                if outcome.stopped_by_time_limit and context.is_main:
                    tqdm.write(f"uppnet-train: time limit of {config.time_limit_s:.0f} s reached at "
                               f"step {completed} of {config.steps}; --resume continues")
                break
    finally:
        del samples  # shuts the loader's worker processes down
        bar.close()
        if metrics_log is not None:
            metrics_log.close()
    return outcome


def _checked_out_dir(config: TrainConfig, resume: bool) -> tuple[Path, Path | None]:
    """(output folder, its newest checkpoint or None); UppnetError when --resume has nothing to
    resume or a fresh run would mix with an old one."""
    if not config.train_index:
        raise UppnetError("train_index is not set in the training config")
    out_dir = Path(config.out_dir)
    existing = latest_checkpoint(out_dir)
    if resume and existing is None:
        raise UppnetError("--resume given but there is no checkpoint-*.pt to resume from", out_dir)
    if not resume and existing is not None:
        raise UppnetError(f"already holds {existing.name}: pass --resume to continue it, or choose "
                          f"another --out", out_dir)
    return out_dir, existing


def _model_and_optimizer(config: TrainConfig, resume: bool, existing: Path | None,
                         context: DistributedContext, device: torch.device):
    """(model on ``device``, Adam, start step, seconds trained before): seeded fresh weights,
    the warm start's, or the resumed checkpoint's (with its optimiser and RNG state)."""
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    random.seed(config.seed)
    model = UPPNet(config.model)
    if config.init_weights and not resume:
        load_initial_weights(model, config.init_weights, config.model)
        if context.is_main:
            print(f"uppnet-train: warm start from {config.init_weights} (fresh optimiser, step 0)")
    elif config.init_weights and context.is_main:
        print("uppnet-train: --resume: the checkpoint's weights are used, init_weights is ignored")
    model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    start_step, elapsed_before = 0, 0.0
    if resume:
        payload = load_checkpoint(existing)
        if checkpoint_model_config(payload, existing) != config.model:
            raise UppnetError("the checkpoint's model config differs from the [model] of the "
                              "training config", existing)
        if "optimizer" not in payload:
            raise UppnetError("the checkpoint holds no optimiser state, so training cannot resume "
                              "from it", existing)
        model.load_state_dict(payload["model"])
        optimizer.load_state_dict(payload["optimizer"])
        start_step = int(payload["step"])
        elapsed_before = float(payload.get("elapsed_s", 0.0))
        rng_states = payload.get("rng", [])
        if len(rng_states) == context.world_size:
            restore_rng_state(rng_states[context.rank])
        elif context.is_main:
            print(f"uppnet-train: the checkpoint was written by {len(rng_states)} process(es), this run "
                  f"has {context.world_size}: the pair shards and RNG states start afresh")
    return model, optimizer, start_step, elapsed_before


def _validation_columns(model: UPPNet, val_records: list, config: TrainConfig,
                        context: DistributedContext, completed: int) -> dict:
    """The val_* columns of the metrics row of step ``completed`` (and the printed line)."""
    summary = validate(model, val_records, config, context)
    if context.is_main:
        tqdm.write(f"step {completed} validation: {format_summary(summary)}")
    return dict(val_pairs=summary.num_pairs, val_rr=summary.registration_recall,
                val_re=summary.rotation_error_deg, val_te=summary.translation_error,
                val_ir=summary.inlier_ratio,
                **{f"val_{name}": value for name, value in summary.recalls().items()})


def _checkpoint(out_dir: Path, completed: int, model: UPPNet, optimizer, config: TrainConfig,
                context: DistributedContext, elapsed_s: float) -> Path | None:
    """Write the checkpoint of step ``completed`` (rank 0; every rank gathers its RNG state)
    and prune old ones; returns its path on rank 0, None elsewhere."""
    rng_states = context.all_gather(capture_rng_state())
    if not context.is_main:
        return None
    path = save_checkpoint(checkpoint_path(out_dir, completed), {
        "step": completed, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
        "model_config": config.model.to_dict(), "train_config": config.to_dict(),
        "rng": rng_states, "world_size": context.world_size, "elapsed_s": elapsed_s})
    prune_checkpoints(out_dir, config.log.keep_checkpoints)
    return path


class Schedule:
    """When to validate, checkpoint and stop, by step counts and by wall time.

    ``decide(completed)`` -> (validate, checkpoint, stop) after ``completed`` steps: validate every
    ``validate_every`` steps or ``validate_interval_s`` seconds after the previous validation (or
    the start of this invocation), checkpoint likewise, and stop at ``steps`` or after the first
    step that ends past ``time_limit_s``; the last step always checkpoints and (with
    ``validate_at_end``) validates. Under DDP, rank 0's decision is used by every rank.
    """

    def __init__(self, config: TrainConfig, session_start: float):
        self.config = config
        self.session_start = session_start
        self.last_validation = session_start
        self.last_checkpoint = session_start

    def decide(self, completed: int) -> tuple[bool, bool, bool]:
        config, now = self.config, time.perf_counter()
        stop = completed >= config.steps or (
            config.time_limit_s > 0 and now - self.session_start >= config.time_limit_s)
        validate = (_every(completed, config.validate_every)
                    or _elapsed(now, self.last_validation, config.validate_interval_s)
                    or (stop and config.validate_at_end))
        checkpoint = (stop or _every(completed, config.checkpoint_every)
                      or _elapsed(now, self.last_checkpoint, config.checkpoint_interval_s))
        return validate, checkpoint, stop

    def validated(self) -> None:
        self.last_validation = time.perf_counter()

    def checkpointed(self) -> None:
        self.last_checkpoint = time.perf_counter()


def _every(completed: int, every: int) -> bool:
    return every > 0 and completed % every == 0


def _elapsed(now: float, since: float, interval_s: float) -> bool:
    return interval_s > 0 and now - since >= interval_s


def spread_selection(records: list, count: int) -> list:
    """``count`` entries of ``records`` spread evenly over it (all of them when count >= len),
    in index order: entry floor(i * len / count) for i = 0 .. count-1."""
    if count >= len(records):
        return list(records)
    return [records[(i * len(records)) // count] for i in range(count)]


def _train_step(step: int, config: TrainConfig, sample, trainer, model: UPPNet,
                optimizer: torch.optim.Optimizer, context: DistributedContext) -> dict:
    """One optimiser step on ``sample`` (the PairSample of ``step``, torch tensors on the model's
    device); returns its metrics row (without time_s; data_s is set by the caller)."""
    loaded = time.perf_counter()
    lr = config.learning_rate(step)
    for group in optimizer.param_groups:
        group["lr"] = lr
    optimizer.zero_grad(set_to_none=True)
    terms = trainer(sample)
    terms[0].backward()
    parameters = [p for p in model.parameters() if p.grad is not None]
    max_norm = config.grad_clip_norm if config.grad_clip_norm > 0 else math.inf
    grad_norm = float(torch.nn.utils.clip_grad_norm_(parameters, max_norm)) if parameters else 0.0
    # After DDP's all-reduce every rank holds the same gradients, so all ranks agree on skipping.
    skipped = not math.isfinite(grad_norm)
    if skipped:
        optimizer.zero_grad(set_to_none=True)
    else:
        optimizer.step()
    losses = context.mean(torch.stack([term.detach().reshape(()) for term in terms]))
    finished = time.perf_counter()
    if any(p.is_cuda for p in model.parameters()):
        torch.cuda.synchronize()
        finished = time.perf_counter()
    row = {"step": step + 1, "data_s": 0.0, "step_s": finished - loaded,
           "lr": lr, "grad_norm": grad_norm, "skipped": int(skipped),
           "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    row.update({name: float(value) for name, value in zip(LOSS_TERMS, losses.tolist())})
    return row


def _progress_line(row: dict, total_steps: int) -> str:
    losses = "  ".join(f"{name} {row[name]:.4f}" for name in LOSS_TERMS)
    return (f"step {row['step']}/{total_steps}  {losses}  lr {row['lr']:.2e}  "
            f"{row['data_s'] + row['step_s']:.2f} s/it  rss {row['max_rss_mb']:.0f} MB")


def validate(model: UPPNet, records: list, config: TrainConfig,
             context: DistributedContext) -> EvaluationSummary:
    """Register ``records`` with the reference pipeline, split over the ranks; every rank gets the
    same summary. The model goes back to train mode afterwards."""
    mine = records[context.rank::context.world_size]
    # the reference pipeline runs its learned blocks on NumPy arrays: a CPU copy of the model
    on_cpu = model if all(p.device.type == "cpu" for p in model.parameters()) \
        else copy.deepcopy(model).cpu()
    rows = evaluate_records(on_cpu, mine, config.model, seed=config.seed,
                            supervision=config.supervision)
    gathered = [row for part in context.all_gather(rows) for row in part]
    model.train()
    return summarize(gathered)


# command line -----------------------------------------------------------------------------
def _train_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="uppnet-train",
        description="Train UPPNet (also: 'uppnet-train evaluate --help').")
    parser.add_argument("--config", required=True, help="training TOML file")
    parser.add_argument("--out", help="output folder (overrides out_dir of the config)")
    parser.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in the output folder")
    parser.add_argument("--steps", type=int, help="total optimiser steps (overrides steps of the config)")
    parser.add_argument("--threads", type=int, help="torch threads per process (overrides num_threads)")
    parser.add_argument("--train-index", help="train pairs.jsonl (overrides train_index of the config)")
    parser.add_argument("--val-index", help="val pairs.jsonl (overrides val_index; '' = no validation)")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"),
                        help="where the model trains (overrides device; default cpu)")
    parser.add_argument("--workers", type=int, help="DataLoader worker processes (overrides num_workers)")
    parser.add_argument("--init-weights", help="warm start from this checkpoint / released .pt "
                        "(overrides init_weights; '' = random init); ignored with --resume")
    return parser


def _evaluate_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="uppnet-train evaluate",
        description="Register the pairs of an index with a checkpoint (reference pipeline) and "
                    "print RR / RE / TE / IR / rho_s / rho_p.")
    parser.add_argument("--checkpoint", required=True, help="checkpoint-*.pt written by uppnet-train")
    parser.add_argument("--index", required=True, help="pairs.jsonl")
    parser.add_argument("--limit", type=int, help="only the first N pairs")
    parser.add_argument("--json", help="also write the summary and every pair to this JSON file")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="RANSAC seed (default 0)")
    return parser


def train_command(argv: list[str]) -> int:
    args = _train_parser().parse_args(argv)
    config = load_train_config(args.config)
    changes = {}
    if args.out is not None:
        changes["out_dir"] = str(Path(args.out).resolve())
    if args.steps is not None:
        changes["steps"] = args.steps
    if args.threads is not None:
        changes["num_threads"] = args.threads
    if args.device is not None:
        changes["device"] = args.device
    if args.workers is not None:
        changes["num_workers"] = args.workers
    for option, key in ((args.train_index, "train_index"), (args.val_index, "val_index"),
                        (args.init_weights, "init_weights")):
        if option is not None:  # relative to the current folder, like --out
            changes[key] = str(Path(option).resolve()) if option else ""
    config = config.replace(**changes) if changes else config
    outcome = run_training(config, resume=args.resume)
    if outcome.rows and int(os.environ.get("RANK", "0")) == 0:
        last = outcome.rows[-1]
        print(f"uppnet-train: finished at step {outcome.final_step}; "
              + "  ".join(f"{name} {last[name]:.4f}" for name in LOSS_TERMS)
              + (f"; checkpoint {outcome.last_checkpoint}" if outcome.last_checkpoint else ""))
    return 0


def evaluate_command(argv: list[str]) -> int:
    args = _evaluate_parser().parse_args(argv)
    if args.limit is not None and args.limit < 1:
        raise UppnetError(f"--limit must be >= 1, got {args.limit}")
    if args.threads < 1:
        raise UppnetError(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    model, config, payload = load_model_from_checkpoint(args.checkpoint)
    records = load_pairs(args.index)
    if args.limit is not None:
        records = records[:args.limit]
    if not records:
        raise UppnetError("the index holds no pairs", args.index)

    def report(i: int, row) -> None:
        verdict = "ok  " if row.registered else "FAIL"
        print(f"[{i + 1}/{len(records)}] {verdict} seq {row.sequence} frame {row.query_frame}: "
              f"RE {row.rotation_error_deg:.3f} deg  TE {row.translation_error:.3f} m  "
              f"IR {100 * row.inlier_ratio:.1f}%  inliers {row.inlier_count}  ({row.reason})  "
              f"best submap ranked {row.best_submap_rank}/{row.num_submaps}, half-overlap "
              f"{row.half_overlap_rank}  "
              f"{row.seconds:.1f} s", flush=True)

    rows = evaluate_records(model, records, config, seed=args.seed, on_pair=report)
    summary = summarize(rows)
    print(f"checkpoint step {payload['step']}: {format_summary(summary)}")
    if args.json:
        document = {"checkpoint": portable_path(args.checkpoint), "step": int(payload["step"]),
                    "index": portable_path(args.index), "summary": summary.as_dict(),
                    "pairs": [asdict(row) for row in rows]}
        Path(args.json).write_text(json.dumps(_finite_or_null(document), indent=2) + "\n")
    return 0


def release_command(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="uppnet-train release",
        description="Write the weights-only copy of a checkpoint (no optimiser / RNG state), "
                    "the file that ships under models/.")
    parser.add_argument("checkpoint", help="checkpoint-*.pt written by uppnet-train")
    parser.add_argument("out", help="file to write (.pt); never overwritten without --force")
    parser.add_argument("--force", action="store_true", help="replace an existing output file")
    args = parser.parse_args(argv)
    written = release_checkpoint(args.checkpoint, args.out, overwrite=args.force)
    size_mb = written.stat().st_size / 2**20
    print(f"uppnet-train release: wrote {written} ({size_mb:.1f} MB)")
    return 0


def _finite_or_null(value):
    """``value`` with every NaN / inf float replaced by None (strict JSON)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite_or_null(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(item) for item in value]
    return value


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv and argv[0] == "evaluate":
            return evaluate_command(argv[1:])
        if argv and argv[0] == "release":
            return release_command(argv[1:])
        if argv and argv[0] == "calibrate":
            from uppnet.calibrate import calibrate_command
            return calibrate_command(argv[1:])
        if argv and argv[0] == "train":
            argv = argv[1:]
        return train_command(argv)
    except UppnetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
