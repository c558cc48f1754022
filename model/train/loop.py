"""The training loop: per epoch, train on every batch, validate when due, save.

    yolo3d train --data DIR --preset fast --epochs N --out runs/NAME [--config F.json] [--resume]

A run folder holds `last.pt` (every epoch), `best.pt` (best validation Car AP_3D moderate R40),
`metrics.csv` (one row per epoch: mean loss terms, learning rate, validation APs), `steps.csv`
(loss terms of every step), `loss.png` and `config.json`. Checkpoints hold only tensors and
plain Python values, so they load with `torch.load(..., weights_only=True)`.

Several GPUs or machines: `torchrun --nproc_per_node G -m yolo3d.cli train ...` runs
DistributedDataParallel (NCCL on CUDA, gloo on CPU); rank 0 validates and writes.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from yolo3d.model.checkpoint import load_checkpoint, save_checkpoint
from yolo3d.model.coding import decode_head, make_anchors
from yolo3d.model.config import Config
from yolo3d.model.eval.evaluation import evaluate_labels
from yolo3d.model.networks import Up, Yolo3D, body_index
from yolo3d.model.predict import predict_frames, resolve_device
from yolo3d.model.results import split_frame_ids
from yolo3d.model.train.dataset import KittiDataset, collate
from yolo3d.model.train.gt_database import Database, load_database
from yolo3d.model.train.log import append_csv, drop_rows_after, format_epoch, plot_losses
from yolo3d.model.train.loss import loss_terms, yolo_loss
from yolo3d.model.train.options import RunOptions, ValSet, per_root, validation_sets
from yolo3d.model.train.sampler import MixedSampler
from yolo3d.model.train.targets import ignore_mask

# loss.png is redrawn after an epoch only if this long has passed since the last drawing (and
# always after the last epoch of a run): drawing takes about half a second, as long as a whole
# epoch of a small run.
PLOT_EVERY_S = 30.0


def lr_at(step: int, total: int, config: Config) -> float:
    """One-cycle schedule: linear warm-up to the peak, then cosine down to 1/100 of it."""
    t = config.train
    warm = max(1, int(total * t.warmup_fraction))
    if step < warm:
        return t.lr * (0.1 + 0.9 * step / warm)
    progress = min(1.0, (step - warm) / max(1, total - warm))
    return t.lr * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * progress)))


def forward_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """The dtype autocast runs the networks in for config.train.precision on this device, or
    None for plain fp32. Loss and optimiser stay fp32 either way."""
    if precision == "fp32" or (precision == "auto" and device.type != "cuda"):
        return None
    return torch.float16 if device.type == "cuda" else torch.bfloat16


def grad_scaler(device: torch.device, amp_dtype: torch.dtype | None) -> torch.amp.GradScaler:
    """The gradient scaler for this precision: on only for float16, whose small gradients
    would flush to zero unscaled; bfloat16 has float32's exponent range and needs none."""
    return torch.amp.GradScaler(device.type, enabled=amp_dtype == torch.float16)


def dtype_name(amp_dtype: torch.dtype | None) -> str:
    """What metrics.csv and the benchmark call the precision a step ran in: float32,
    bfloat16 or float16."""
    return str(amp_dtype or torch.float32).removeprefix("torch.")


def train_step(net: nn.Module, optimizer, scaler, batch: dict, anchors: np.ndarray,
               config: Config, device: torch.device, amp_dtype: torch.dtype | None
               ) -> dict[str, float]:
    """One optimiser step on a collated batch -> the loss terms (floats). net may be the DDP
    wrapper; the networks run under autocast when amp_dtype is set, the loss in float32."""
    with torch.autocast(device_type=device.type, dtype=amp_dtype or torch.float32,
                        enabled=amp_dtype is not None):
        head = net(batch["voxels"].to(device), batch["num_points"].to(device),
                   batch["coords"].to(device), batch["batch_size"])
    ignore = batch_ignore(head, batch, anchors, config).to(device)
    terms = yolo_loss(head.float(), batch["obj"].to(device), batch["box"].to(device),
                      batch["cls"].to(device), ignore, config, batch["direction"].to(device))
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(terms["total"]).backward()
    scaler.unscale_(optimizer)
    nn.utils.clip_grad_norm_(net.parameters(), config.train.grad_clip)
    scaler.step(optimizer)
    scaler.update()
    return {k: float(v.detach()) for k, v in terms.items()}


def cpu_has_native_bf16() -> bool:
    """Whether oneDNN runs bfloat16 natively here (AVX512-BF16 or AMX); without it bfloat16
    is emulated and slower than fp32. A private torch probe, so any failure reads as no."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except Exception:
        return False


def batch_ignore(head: torch.Tensor, batch: dict, anchors: np.ndarray, config: Config) -> torch.Tensor:
    """Predictors whose decoded box overlaps a ground truth or a box to ignore above
    config.ignore_iou: (B, H, W, A) bool, left out of the no-object term."""
    out = []
    h = head.detach().float().cpu().numpy()
    for b in range(h.shape[0]):
        boxes, _, _ = decode_head(h[b], anchors, config)
        targets = np.concatenate([batch["gt_boxes"][b], batch["ignore_boxes"][b]])
        out.append(ignore_mask(boxes.reshape(-1, 7), targets, config.ignore_iou).reshape(boxes.shape[:3]))
    return torch.from_numpy(np.stack(out))


def validation_aps(gts, dts, config: Config) -> dict[str, float]:
    """Car AP_BEV and AP_3D (strict thresholds), R11 and R40, easy / moderate / hard."""
    result = evaluate_labels(gts, dts, classes=("Car",)).to_json()["ap"]["strict"]["Car"]
    return {f"{m}_{r}_{d}": float(result[m][r][d]) for m in ("bev", "3d")
            for r in ("R11", "R40") for d in ("easy", "moderate", "hard")}


def _distributed() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment; (0, 1, 0) alone."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def _param_checksum(model: nn.Module) -> float:
    return float(sum(p.detach().double().sum() for p in model.parameters()))


@dataclass
class _Run:
    """Everything one invocation of `train` works with; step, best, history and plotted_at
    change as it goes."""

    config: Config
    opts: RunOptions
    out: Path
    device: torch.device
    rank: int
    world: int
    model: nn.Module
    net: nn.Module  # the model, or its DistributedDataParallel wrapper
    optimizer: torch.optim.Optimizer
    scaler: torch.amp.GradScaler
    amp_dtype: torch.dtype | None
    datasets: list[KittiDataset]  # one per data root
    mix: MixedSampler | None  # several roots, or a mix given; else torch's samplers
    anchors: np.ndarray
    val_sets: list[ValSet]
    steps_per_epoch: int
    total_steps: int
    start_epoch: int
    last_epoch: int  # of this invocation (--stop-after-epochs may end it early)
    step: int
    best: float
    history: list[dict]
    plotted_at: float = -math.inf

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def train(config: Config, opts: RunOptions) -> dict:
    """Train (or resume) a run; returns the last epoch's summary. Each epoch: train on every
    batch, then (rank 0) validate when due and save."""
    run = _start(config, opts)
    summary: dict = {}
    for epoch in range(run.start_epoch, run.last_epoch):
        summary = _train_epoch(run, epoch)
        if run.is_main:
            _validate(run, epoch, summary)
            _save(run, epoch, summary)
    if run.world > 1:
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    return summary


def _start(config: Config, opts: RunOptions) -> _Run:
    """Devices and ranks, the resumed state if asked, the data, the model and its optimiser."""
    rank, world, local_rank = _distributed()
    device = resolve_device(opts.device, local_rank)
    if world > 1:
        torch.distributed.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    out = Path(opts.out)
    is_main = rank == 0
    if is_main:
        out.mkdir(parents=True, exist_ok=True)

    start_epoch, step, best, history = 0, 0, -1.0, []
    state = None
    if opts.resume:
        state = load_checkpoint(out / "last.pt", device)
        config = Config.from_dict(state["config"])  # a resumed run keeps its own config...
        # ...unless told to run longer, or in another precision (the hardware may have changed).
        resumable = {k: opts.extra[k] for k in ("epochs", "precision") if k in opts.extra}
        if resumable:
            config = config.replace(train=dataclasses.replace(config.train, **resumable))
        start_epoch, step, best, history = state["epoch"], state["step"], state["best"], state["history"]
        if is_main:  # an interrupted epoch logged steps the checkpoint never saw: they are redone
            drop_rows_after(out / "steps.csv", "step", step)
            drop_rows_after(out / "metrics.csv", "epoch", start_epoch)

    torch.manual_seed(config.seed)
    roots = opts.data_roots
    database = _gt_database(opts.gt_database, config) if opts.gt_database is not None else None
    datasets = [KittiDataset(root, split_frame_ids(root, split)[: opts.max_train_frames], config,
                             train=True, source=i, database=database)
                for i, (root, split) in enumerate(zip(roots, per_root(
                    opts.train_split, len(roots), "--train-split")))]
    sizes = [len(d) for d in datasets]
    mix = None
    if opts.mix is not None or len(datasets) > 1:  # no mix given: in proportion to the frames
        weights = sizes if opts.mix is None else per_root(opts.mix, len(roots), "--mix")
        mix = MixedSampler(sizes, weights, config.seed, rank=rank, world=world)
    val_sets = validation_sets(opts)
    model = Yolo3D(config).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.train.lr,
                                  weight_decay=config.train.weight_decay)
    amp_dtype = forward_dtype(config.train.precision, device)
    if amp_dtype == torch.bfloat16 and not cpu_has_native_bf16() and is_main:
        warnings.warn("precision mixed: this CPU has no native bfloat16 (AVX512-BF16 or AMX), "
                      "so it is emulated and slower than fp32", stacklevel=3)
    if (config.train.precision == "auto" and device.type == "cpu" and is_main and opts.progress
            and cpu_has_native_bf16()):
        print("yolo3d train: fp32 on this CPU, which runs bfloat16 natively: --precision mixed "
              "trains about 1.4x faster (docs/training.md, Mixed precision)", file=sys.stderr)
    scaler = grad_scaler(device, amp_dtype)
    if state is None and opts.init is not None:
        _load_init(model, config, Path(opts.init), device, is_main and opts.progress)
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        if scaler.is_enabled() and state["scaler"]:  # empty when saved by a disabled scaler
            scaler.load_state_dict(state["scaler"])
    net = nn.parallel.DistributedDataParallel(model) if world > 1 else model

    per_rank = math.ceil(sum(sizes) / world)
    steps_per_epoch = math.ceil(per_rank / config.train.batch_size)
    if opts.steps_per_epoch:
        steps_per_epoch = min(steps_per_epoch, opts.steps_per_epoch)
    if is_main:
        (out / "config.json").write_text(json.dumps(config.to_dict(), indent=2))
    last_epoch = config.train.epochs
    if opts.stop_after is not None:
        last_epoch = min(last_epoch, start_epoch + opts.stop_after)
    return _Run(config=config, opts=opts, out=out, device=device, rank=rank, world=world,
                model=model, net=net, optimizer=optimizer, scaler=scaler, amp_dtype=amp_dtype,
                datasets=datasets, mix=mix, anchors=make_anchors(config), val_sets=val_sets,
                steps_per_epoch=steps_per_epoch,
                total_steps=steps_per_epoch * config.train.epochs, start_epoch=start_epoch,
                last_epoch=last_epoch, step=step, best=best, history=history)


def _gt_database(path: Path, config: Config) -> Database:
    """--gt-database, checked against the config before any work: its classes are the run's,
    and train.gt_paste asks for objects (else the database would silently do nothing)."""
    if not any(config.train.gt_paste):
        raise ValueError(f"--gt-database {path}: train.gt_paste is off; set a count per class "
                         f"of {', '.join(config.classes)} in --config, e.g. "
                         '{"train": {"gt_paste": [10, 8, 8]}}')
    database = load_database(path)
    try:
        database.check_classes(config.classes)
    except ValueError as e:
        raise ValueError(f"--gt-database {path}: {e}") from None
    return database


def _load_init(model: nn.Module, config: Config, path: Path, device: torch.device,
               say: bool) -> None:
    """--init: the weights of another run's checkpoint (its optimiser, schedule and history
    stay behind). A checkpoint whose head lacks this run's direction bins gives every weight
    but those new channels, which start afresh; one whose 3DNet differs only in its pools and
    'up' layers (an output stride of 8 into one of 4), or ends sooner, gives every weight of
    the convolutions both have, renumbered, and the 'up' layers it lacks start afresh. Weights of another shape
    (another preset) are a ValueError that says so."""
    state = load_checkpoint(path, device)
    weights = dict(state["model"])
    old = Config.from_dict(state["config"])
    renumbered = _renumber_body(weights, old, config)
    fresh = _widen_head(weights, old, config, model)
    new_ups = _fresh_ups(weights, model)
    try:
        model.load_state_dict(weights)
    except RuntimeError as e:
        preset = state["config"].get("preset", "?")
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"--init {path}: its weights ({preset} preset) do not fit this "
                         f"run's network: {first}") from None
    if say:
        extra = f"; the head's {fresh} new channels per anchor start afresh" if fresh else ""
        if renumbered:
            n_old, n_new = (sum(1 for layer in c.net_layers if layer[0] == "conv")
                            for c in (old, config))
            extra += (f"; its 3DNet had output stride {old.output_stride} and {n_old} "
                      f"convolutions, this one {config.output_stride} and {n_new} (its first "
                      f"{n_new} carried over)")
        if new_ups:
            extra += f"; its {new_ups} 'up' layer(s) start afresh"
        print(f"yolo3d train: starting from the weights of {path} (epoch {state['epoch']})"
              f"{extra}", file=sys.stderr)


def _renumber_body(weights: dict, old: Config, new: Config) -> bool:
    """Where this 3DNet body holds the checkpoint's convolutions, or the first of them, and
    differs in its pools or 'up' layers (a finer or coarser head, a shorter tail), rename the
    checkpoint's body weights to this body's module indices (nn.Sequential numbers the pools
    too) and drop those of convolutions it lacks and of the checkpoint's 'up' layers (an 'up'
    of this body starts afresh: _fresh_ups). -> whether anything was renamed."""
    def convs(layers: tuple) -> list:
        return [layer for layer in layers if layer[0] == "conv"]

    kept = convs(new.net_layers)
    if old.net_layers == new.net_layers or convs(old.net_layers)[:len(kept)] != kept:
        return False

    def conv_starts(layers: tuple) -> list[int]:
        return [i for i, layer in zip(body_index(layers), layers) if layer[0] == "conv"]

    old_index = body_index(old.net_layers)
    moved = dict(zip(conv_starts(old.net_layers), conv_starts(new.net_layers)))  # both have
    renamed = {}
    for name, value in weights.items():
        parts = name.split(".")
        if name.startswith("net.body.") and len(parts) > 3:
            first = int(parts[2])
            base = max(s for s in old_index if s <= first)  # the layer the module belongs to
            if base not in moved:  # an 'up' (this body's start afresh), or a conv it lacks
                continue
            parts[2] = str(moved[base] + first - base)
        renamed[".".join(parts)] = value
    weights.clear()
    weights.update(renamed)
    return True


def _fresh_ups(weights: dict, model: nn.Module) -> int:
    """Give `weights` this model's own initial weights for every 'up' layer the checkpoint
    lacks (a neck added to a body that had none), and for the head too where the neck changed
    its width. -> how many layers were added."""
    own, added = model.state_dict(), 0
    for name, module in model.named_modules():
        if isinstance(module, Up) and not any(k.startswith(name + ".") for k in weights):
            weights.update({k: v for k, v in own.items() if k.startswith(name + ".")})
            added += 1
    if added and weights["net.head.weight"].shape != own["net.head.weight"].shape:
        # The head now reads the neck's channels, as many as the body gave it or not.
        weights.update({k: v for k, v in own.items() if k.startswith("net.head.")})
    return added


def _widen_head(weights: dict, old: Config, new: Config, model: nn.Module) -> int:
    """Where only the direction bins differ, give `weights` this model's head shape: each
    anchor's first channels from the checkpoint, the added ones as the model initialised
    them. -> the number of channels added per anchor (0: nothing changed)."""
    added = new.anchor_channels - old.anchor_channels
    if (added <= 0 or old.direction_bins or old.classes != new.classes
            or old.num_anchors_per_cell != new.num_anchors_per_cell):
        return 0
    own = model.state_dict()
    a = new.num_anchors_per_cell
    for name in ("net.head.weight", "net.head.bias"):
        src = weights[name]
        dst = own[name].clone()
        dst.view(a, new.anchor_channels, *dst.shape[1:])[:, :old.anchor_channels] = \
            src.view(a, old.anchor_channels, *src.shape[1:])
        weights[name] = dst
    return added


def _train_epoch(run: _Run, epoch: int) -> dict:
    """One pass over the training frames (this rank's share) -> the epoch's row: mean loss
    terms, learning rate, seconds, precision (and the ranks' weight checksums)."""
    from tqdm import tqdm

    config, device = run.config, run.device
    for d in run.datasets:
        d.set_epoch(epoch)
    dataset = (run.datasets[0] if len(run.datasets) == 1
               else torch.utils.data.ConcatDataset(run.datasets))
    if run.mix is not None:
        sampler = run.mix
        sampler.set_epoch(epoch)
    elif run.world > 1:
        sampler = torch.utils.data.distributed.DistributedSampler(
            dataset, run.world, run.rank, shuffle=True, seed=config.seed)
        sampler.set_epoch(epoch)
    else:
        sampler = torch.utils.data.RandomSampler(
            dataset, generator=torch.Generator().manual_seed(config.seed * 100003 + epoch))
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=config.train.batch_size, sampler=sampler, collate_fn=collate,
        num_workers=config.train.workers, persistent_workers=False,
        pin_memory=device.type == "cuda")
    run.net.train()
    terms = loss_terms(config)
    sums = {k: 0.0 for k in terms}
    n_steps = 0
    t0 = time.time()
    bar = tqdm(loader, total=run.steps_per_epoch, desc=f"epoch {epoch + 1}/{config.train.epochs}",
               disable=not (run.opts.progress and run.is_main), dynamic_ncols=True)
    for i, batch in enumerate(bar):
        if i >= run.steps_per_epoch:
            break
        lr = lr_at(run.step, run.total_steps, config)
        for group in run.optimizer.param_groups:
            group["lr"] = lr
        values = train_step(run.net, run.optimizer, run.scaler, batch, run.anchors, config,
                            device, run.amp_dtype)
        for k in terms:
            sums[k] += values[k]
        n_steps += 1
        run.step += 1
        if run.is_main:
            append_csv(run.out / "steps.csv", {"epoch": epoch + 1, "step": run.step, "lr": lr,
                                                **values})
            bar.set_postfix({k: f"{values[k]:.3f}" for k in ("total", "coord", "obj", "noobj", "cls")})
    bar.close()

    row = {"epoch": epoch + 1, "step": run.step, "lr": lr_at(run.step, run.total_steps, config),
           "seconds": round(time.time() - t0, 1),
           "precision": dtype_name(run.amp_dtype),
           **{k: sums[k] / max(1, n_steps) for k in terms}}
    if device.type == "cuda":  # what the next run's batch size can be chosen from
        row["gpu_max_mem_gb"] = round(torch.cuda.max_memory_allocated(device) / 1e9, 2)
    if run.world > 1:
        sums_all = [None] * run.world
        torch.distributed.all_gather_object(sums_all, _param_checksum(run.model))
        row["rank_checksums"] = json.dumps(sums_all)
    return row


def _validate(run: _Run, epoch: int, row: dict) -> None:
    """Every val_every epochs and after the last: Car AP_BEV / AP_3D on each val source's
    frames, into the row (the first source's under the plain names)."""
    config = run.config
    if (epoch + 1) % config.train.val_every != 0 and epoch + 1 != config.train.epochs:
        return
    for val in run.val_sets:
        if not val.frame_ids:
            continue
        gts, dts = predict_frames(run.model, val.root, val.frame_ids, config, run.device,
                                  config.eval_score_threshold, progress=run.opts.progress)
        prefix = f"{val.label}/" if val.label else ""
        row.update({prefix + k: v for k, v in validation_aps(gts, dts, config).items()})


def _save(run: _Run, epoch: int, row: dict) -> None:
    """The row into metrics.csv and the history; last.pt, and best.pt when the validated
    AP_3D improved; the loss curve when due; the epoch's line."""
    run.history.append(row)
    append_csv(run.out / "metrics.csv", row)
    validated = "3d_R40_moderate" in row
    score = row.get("3d_R40_moderate", -1.0)
    args = (run.model, run.optimizer, run.scaler, run.config, epoch + 1, run.step)
    data = run.opts.data_description
    save_checkpoint(run.out / "last.pt", *args, max(run.best, score), run.history, data)
    if validated and score > run.best:
        run.best = score
        save_checkpoint(run.out / "best.pt", *args, run.best, run.history, data)
    if epoch + 1 == run.last_epoch or time.monotonic() - run.plotted_at >= PLOT_EVERY_S:
        plot_losses(run.out / "steps.csv", run.out / "loss.png")
        run.plotted_at = time.monotonic()
    if run.opts.progress:
        print(format_epoch(row), flush=True)
