"""Training loops of the learned policies: behaviour cloning and GoalGAIL, on windows of demonstrations.

A window is 11 s of history and the next 20 s of one aircraft at 1 Hz (positions in metres, runway frame,
z MSL) with the goal that flight reached (``planner.demos.windows.Windows``). Windows are split into training and
validation sets *by scene file* (windows of one flight overlap, so a split by window would leak), seeded.

- BC: the TrajectoryModel's MSE on the future (in the model's scaled, heading-aligned units; see
  ``planner.learned``).
- GoalGAIL: the same generator, trained with ``MSE + adv_weight * BCE(D(h, G(h, g), g), expert)`` (the
  non-saturating adversarial term), alternating with steps of the goal-conditioned discriminator D on
  expert triples (history, future, goal) against generated ones (history, G(h, g), goal).

Both use AdamW with learning rate 3e-3 (the paper's), cosine-annealed over the epochs, and report per epoch
the training loss, validation ADE / FDE (metres, 3-D, over the 20 s; ADE = mean displacement over the samples,
FDE = displacement at 20 s) and, for GoalGAIL, the discriminator's loss and accuracy. Seeded: the same data,
configuration and seed give the same weights (CPU).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Final

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import Tensor, nn

from core.errors import ConfigError, DataError
from planner.demos.tracks import Track, split_tracks
from planner.demos.windows import Windows, make_windows
from planner.learned import (
    ALGOS,
    FUTURE_SAMPLES,
    HEADING_BASELINE_S,
    HISTORY_SAMPLES,
    Discriminator,
    DiscriminatorArgs,
    Features,
    ModelArgs,
    TrajectoryModel,
    featurize,
    from_model_frame,
    scale_future,
    scaled_cv,
    to_model_frame,
    track_heading,
    unscale_future,
)

Array = NDArray[np.float64]

LEARNING_RATE: Final = 3e-3


def require_goals(windows: Windows) -> Windows:
    """The windows whose flight has a goal label (the models are conditioned on it)."""
    return windows if len(windows) == 0 or windows.goal.min() >= 0 else windows.subset(windows.goal >= 0)


def windows_from_tracks(tracks: Sequence[Track], val_fraction: float, seed: int,
                        stride: int = 1) -> tuple[Windows, Windows]:
    """(train, validation) windows of tracks with a goal, split by scene file
    (``planner.demos.tracks.split_tracks``: windows of one flight overlap, and aircraft of one scene fly together,
    so a split by window would leak)."""
    if not 0.0 < val_fraction < 1.0:
        raise ConfigError(f"validation fraction must be in (0, 1), got {val_fraction!r}")
    train_tracks, val_tracks = split_tracks(tracks, val_fraction, seed)
    if not train_tracks or not val_tracks:
        raise DataError(f"need at least two scene files to split off validation data, got "
                        f"{len({t.source for t in tracks})}")
    return make_windows(train_tracks, stride=stride), make_windows(val_tracks, stride=stride)


# --- metrics -------------------------------------------------------------------------------------------------


def displacement_errors(pred: ArrayLike, truth: ArrayLike) -> tuple[float, float]:
    """(ADE, FDE) in metres of predictions (N, 20, 3) against truth (N, 20, 3): mean 3-D displacement over all
    samples, and at the last sample."""
    d = np.linalg.norm(np.asarray(pred) - np.asarray(truth), axis=-1)
    return float(d.mean()), float(d[:, -1].mean())


def constant_velocity_predictions(history: ArrayLike) -> dict[str, Array]:
    """Constant-velocity extrapolations (N, 20, 3) m of histories (N, 11, 3): "last_step" from the last 1 s
    displacement, "chord" from the mean velocity over the last HEADING_BASELINE_S s (the models' skip path)."""
    h = np.asarray(history, dtype=float)
    t = np.arange(1, FUTURE_SAMPLES + 1, dtype=float)[None, :, None]
    last = h[:, -1:, :]
    v1 = h[:, -1:, :] - h[:, -2:-1, :]
    vk = (h[:, -1:, :] - h[:, -1 - HEADING_BASELINE_S : -HEADING_BASELINE_S, :]) / HEADING_BASELINE_S
    return {"last_step": last + v1 * t, "chord": last + vk * t}


# --- prepared tensors ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Prepared:
    """Training tensors of N windows: history (N, 6, 11), context (N, 5), goal (N,), cv (N, 20, 3) and target
    (N, 20, 3) (scaled psi-frame units), plus the features (for converting predictions back to metres) and the
    true futures (N, 20, 3) m."""

    history: Tensor
    context: Tensor
    goal: Tensor
    cv: Tensor
    target: Tensor
    feats: Features
    future_m: Array

    def __len__(self) -> int:
        return int(self.goal.shape[0])

    def batch(self, idx: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        return self.history[idx], self.context[idx], self.goal[idx], self.cv[idx], self.target[idx]


def short_history_augment(windows: Windows, fraction: float, rng: np.random.Generator) -> tuple[Array, Array]:
    """Histories (N, 11, 3) where a random ``fraction`` keep only their last k = 1..10 samples, padded at the
    front by repeating the first kept one (as the policy pads short histories), and the fallback headings (N,)
    rad (psi of the full window), so that the model learns what a fresh start looks like."""
    hist = windows.history.astype(np.float64)
    fallback = track_heading(hist)
    n = len(windows)
    pick = np.flatnonzero(rng.random(n) < fraction)
    for i, k in zip(pick, rng.integers(1, HISTORY_SAMPLES, size=pick.size), strict=True):
        hist[i, : HISTORY_SAMPLES - k] = hist[i, HISTORY_SAMPLES - k]
    return hist, fallback


def prepare(windows: Windows, short_fraction: float = 0.0, seed: int = 0) -> Prepared:
    """Features and scaled targets of windows (see Prepared); ``short_fraction`` of them get short histories."""
    if short_fraction > 0:
        hist, fallback = short_history_augment(windows, short_fraction, np.random.default_rng(seed))
        feats = featurize(hist, fallback)
    else:
        feats = featurize(windows.history)
    target = scale_future(to_model_frame(windows.future, feats))
    return Prepared(
        history=torch.from_numpy(feats.history),
        context=torch.from_numpy(feats.context),
        goal=torch.from_numpy(windows.goal.astype(np.int64)),
        cv=torch.from_numpy(scaled_cv(feats)),
        target=torch.from_numpy(target),
        feats=feats,
        future_m=windows.future.astype(np.float64),
    )


def predict_prepared(model: TrajectoryModel, data: Prepared, batch_size: int = 4096,
                     goal: Tensor | None = None) -> Array:
    """World-frame predictions (N, 20, 3) m of ``model`` on prepared windows (optionally with other goals)."""
    model.eval()
    outs = []
    goals = data.goal if goal is None else goal
    with torch.inference_mode():
        for i in range(0, len(data), batch_size):
            sl = slice(i, i + batch_size)
            outs.append(model(data.history[sl], data.context[sl], goals[sl], data.cv[sl]).numpy())
    local = unscale_future(np.concatenate(outs, axis=0)) if outs else np.zeros((0, FUTURE_SAMPLES, 3))
    return from_model_frame(local, data.feats)


# --- training ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainConfig:
    """Training settings. ``adv_weight`` is GoalGAIL's weight of the adversarial term in the generator loss;
    ``short_fraction`` the share of training windows whose history is cut short (see short_history_augment);
    ``val_fraction`` the share of scene files held out (``windows_from_tracks``; recorded with the config)."""

    algo: str = "bc"
    epochs: int = 30
    batch_size: int = 256
    lr: float = LEARNING_RATE
    weight_decay: float = 1e-4
    seed: int = 0
    val_fraction: float = 0.15
    adv_weight: float = 0.1
    #: The discriminator's learning rate (None: ``lr``); a third of the generator's keeps it from collapsing to
    #: chance early (measured: 4 epochs of 120 steps, validation accuracy 0.56 against 0.50 at 3e-3).
    disc_lr: float | None = 1e-3
    short_fraction: float = 0.05
    max_steps_per_epoch: int | None = None
    #: The generator's arguments; None: the algorithm's (BC without the goal input, as the paper's baseline).
    model: ModelArgs | None = None
    discriminator: DiscriminatorArgs = field(default_factory=DiscriminatorArgs)

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ConfigError(f"unknown algorithm {self.algo!r}; choose {' or '.join(ALGOS)}")
        if self.epochs < 1 or self.batch_size < 1:
            raise ConfigError("epochs and batch size must be at least 1")
        if not (self.lr > 0 and math.isfinite(self.lr)) or self.weight_decay < 0 or self.adv_weight < 0:
            raise ConfigError("learning rate must be > 0, weight decay and adversarial weight >= 0")
        if not 0.0 <= self.short_fraction < 1.0:
            raise ConfigError(f"short_fraction must be in [0, 1), got {self.short_fraction!r}")
        if self.disc_lr is not None and not (self.disc_lr > 0 and math.isfinite(self.disc_lr)):
            raise ConfigError(f"the discriminator's learning rate must be > 0, got {self.disc_lr!r}")
        if self.max_steps_per_epoch is not None and self.max_steps_per_epoch < 1:
            raise ConfigError("max_steps_per_epoch must be at least 1")

    @property
    def model_args(self) -> ModelArgs:
        """The generator's arguments: ``model``, or the algorithm's default (BC: no goal input; GoalGAIL: with)."""
        return self.model if self.model is not None else ModelArgs(goal_input=self.algo != "bc")

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "model": asdict(self.model_args)}


@dataclass
class TrainResult:
    """The trained generator (eval mode), GoalGAIL's discriminator (None for BC), one metrics dict per epoch
    and the baselines of the validation set (constant-velocity ADE / FDE)."""

    model: TrajectoryModel
    discriminator: Discriminator | None
    epochs: list[dict[str, float]]
    baselines: dict[str, float]
    n_train: int
    n_val: int


def generator_loss(model: TrajectoryModel, disc: Discriminator | None, batch: tuple[Tensor, ...],
                   adv_weight: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The generator's loss on a batch (history, context, goal, cv, target): (total, mse, adversarial, pred).

    ``total = mse + adv_weight * adversarial`` where adversarial = BCE(D(h, pred, g), expert) (zero without a
    discriminator). The discriminator's parameters receive gradients too; the caller steps only the
    generator's optimiser with this loss."""
    history, context, goal, cv, target = batch
    pred = model(history, context, goal, cv)
    mse = nn.functional.mse_loss(pred, target)
    if disc is None:
        adv = torch.zeros((), dtype=mse.dtype)
    else:
        logits = disc(history, pred, context, goal)
        adv = nn.functional.binary_cross_entropy_with_logits(logits, torch.ones_like(logits))
    return mse + adv_weight * adv, mse, adv, pred


def discriminator_loss(disc: Discriminator, batch: tuple[Tensor, ...], generated: Tensor) -> tuple[Tensor, Tensor]:
    """The discriminator's BCE on expert triples (label 1) and generated ones (label 0), and its accuracy
    (fraction of the 2B triples classified correctly, threshold at logit 0)."""
    history, context, goal, _cv, target = batch
    real = disc(history, target, context, goal)
    fake = disc(history, generated.detach(), context, goal)
    loss = (nn.functional.binary_cross_entropy_with_logits(real, torch.ones_like(real))
            + nn.functional.binary_cross_entropy_with_logits(fake, torch.zeros_like(fake))) / 2
    acc = ((real > 0).float().sum() + (fake <= 0).float().sum()) / (real.numel() + fake.numel())
    return loss, acc.detach()


def _disc_eval(disc: Discriminator, model: TrajectoryModel, data: Prepared, batch_size: int = 4096) -> float:
    """Discriminator accuracy on expert vs generated validation triples."""
    disc.eval()
    model.eval()
    correct, total = 0.0, 0
    with torch.inference_mode():
        for i in range(0, len(data), batch_size):
            b = data.batch(torch.arange(i, min(i + batch_size, len(data))))
            pred = model(b[0], b[1], b[2], b[3])
            real = disc(b[0], b[4], b[1], b[2])
            fake = disc(b[0], pred, b[1], b[2])
            correct += float((real > 0).sum() + (fake <= 0).sum())
            total += real.numel() + fake.numel()
    return correct / max(total, 1)


def train(train_set: Windows, val_set: Windows, config: TrainConfig,
          on_step: Callable[[], None] | None = None,
          on_epoch: Callable[[dict[str, float]], None] | None = None) -> TrainResult:
    """Train ``config.algo`` on ``train_set``, validating on ``val_set`` after every epoch.

    ``on_step`` is called after each optimiser step (for a progress bar), ``on_epoch`` with each epoch's
    metrics: epoch, train_loss, train_mse, val_ade_m, val_fde_m, and for GoalGAIL train_adv, disc_loss,
    disc_acc (training batches, averaged), val_disc_acc."""
    train_set, val_set = require_goals(train_set), require_goals(val_set)
    if len(train_set) == 0 or len(val_set) == 0:
        raise DataError(f"need training and validation windows, got {len(train_set)} and {len(val_set)}")
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    data = prepare(train_set, config.short_fraction, config.seed)
    val = prepare(val_set)
    model = TrajectoryModel(config.model_args)
    disc = Discriminator(config.discriminator) if config.algo == "goalgail" else None
    steps_per_epoch = math.ceil(len(data) / config.batch_size)
    if config.max_steps_per_epoch is not None:
        steps_per_epoch = min(steps_per_epoch, config.max_steps_per_epoch)
    total_steps = steps_per_epoch * config.epochs
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total_steps, eta_min=config.lr * 0.01)
    d_opt = d_sched = None
    if disc is not None:
        d_lr = config.lr if config.disc_lr is None else config.disc_lr
        d_opt = torch.optim.AdamW(disc.parameters(), lr=d_lr, weight_decay=config.weight_decay)
        d_sched = torch.optim.lr_scheduler.CosineAnnealingLR(d_opt, T_max=total_steps, eta_min=d_lr * 0.01)
    cv = constant_velocity_predictions(val_set.history)
    baselines: dict[str, float] = {}
    for key, cv_pred in cv.items():
        baselines[f"cv_{key}_ade_m"], baselines[f"cv_{key}_fde_m"] = displacement_errors(cv_pred, val_set.future)
    epochs: list[dict[str, float]] = []
    for epoch in range(1, config.epochs + 1):
        model.train()
        if disc is not None:
            disc.train()
        order = torch.from_numpy(rng.permutation(len(data)))
        sums = {"train_loss": 0.0, "train_mse": 0.0, "train_adv": 0.0, "disc_loss": 0.0, "disc_acc": 0.0}
        for step in range(steps_per_epoch):
            batch = data.batch(order[step * config.batch_size : (step + 1) * config.batch_size])
            total, mse, adv, pred = generator_loss(model, disc, batch, config.adv_weight)
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            sched.step()
            sums["train_loss"] += total.item()
            sums["train_mse"] += mse.item()
            sums["train_adv"] += adv.item()
            if disc is not None and d_opt is not None and d_sched is not None:
                d_loss, d_acc = discriminator_loss(disc, batch, pred)
                d_opt.zero_grad(set_to_none=True)
                d_loss.backward()
                d_opt.step()
                d_sched.step()
                sums["disc_loss"] += d_loss.item()
                sums["disc_acc"] += d_acc.item()
            if on_step is not None:
                on_step()
        metrics: dict[str, float] = {"epoch": float(epoch)}
        keys = ("train_loss", "train_mse") + (("train_adv", "disc_loss", "disc_acc") if disc is not None else ())
        metrics.update({k: sums[k] / steps_per_epoch for k in keys})
        metrics["val_ade_m"], metrics["val_fde_m"] = displacement_errors(predict_prepared(model, val),
                                                                          val_set.future)
        if disc is not None:
            metrics["val_disc_acc"] = _disc_eval(disc, model, val)
        metrics["lr"] = float(sched.get_last_lr()[0])
        epochs.append(metrics)
        if on_epoch is not None:
            on_epoch(metrics)
    model.eval()
    if disc is not None:
        disc.eval()
    return TrainResult(model, disc, epochs, baselines, len(train_set), len(val_set))


def evaluate_model(model: TrajectoryModel, windows: Windows) -> dict[str, float]:
    """ADE / FDE (m) of ``model`` on windows and of the two constant-velocity extrapolations, and the ratio of
    the model's ADE to the better (lower) of the two baselines'."""
    data = prepare(windows)
    out: dict[str, float] = {"windows": float(len(windows))}
    out["model_ade_m"], out["model_fde_m"] = displacement_errors(predict_prepared(model, data), windows.future)
    for key, cv_pred in constant_velocity_predictions(windows.history).items():
        out[f"cv_{key}_ade_m"], out[f"cv_{key}_fde_m"] = displacement_errors(cv_pred, windows.future)
    best_cv = min(out["cv_last_step_ade_m"], out["cv_chord_ade_m"])
    out["ade_ratio_vs_best_cv"] = out["model_ade_m"] / best_cv
    return out

