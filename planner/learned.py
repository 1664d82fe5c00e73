"""Learned policies (behaviour cloning, GoalGAIL): the trajectory model, its prior over primitives, checkpoints.

Numpy at the boundary, torch inside (as stable-baselines3's ``predict``): callers pass numpy histories and get
numpy futures or priors; the network runs in eval mode under ``torch.inference_mode`` on the CPU.

**Model frame.** A history is the last ``HISTORY_SAMPLES`` (11) 1 Hz positions (x, y, z) of one aircraft,
newest last. They are expressed relative to the newest position and rotated into a heading-aligned frame
whose +x is the *track heading* psi: the direction of the horizontal displacement over the last
``HEADING_BASELINE_S`` (3) seconds (a chord over several samples, so that ADS-B-like position noise moves it
by a few degrees only). When that displacement is shorter than ``MIN_CHORD_M`` (a padded, one-sample history)
psi falls back to the state's course column CHI, else to 0. The same function defines psi in training (from
positions only) and in the search, so the model never sees a heading it was not trained with. Horizontal
offsets are divided by ``HORIZONTAL_SCALE_M``, vertical ones by ``VERTICAL_SCALE_M``.

Because the frame forgets where the aircraft is, and a pilot's next 20 s depend on it (where the downwind
ends, where the sector lies), the decoder also gets a small *context*: the newest position relative to the
field centre (x, y / ``CONTEXT_XY_SCALE_M``), its height above the field / ``CONTEXT_Z_SCALE_M`` and
(cos psi, sin psi).

**Network.** A temporal convolutional network (causal dilated 1-D convolutions, two per residual block, dilations
1, 2, 4: a receptive field of 29 >= 11 samples) over 6 channels per sample (the scaled offsets and their
one-second differences) gives the features of the newest sample; the goal one-hot (``airfield.GOAL_NAMES``)
goes through its own MLP; the decoder (an MLP) takes [TCN features, goal features, context] and outputs the
next ``FUTURE_SAMPLES`` (20) positions, t = 1 .. 20 s, in the model frame, as a correction to a
constant-velocity extrapolation along the same chord (so that an untrained decoder already predicts straight
flight). Histories shorter than 11 samples are padded at the front by repeating their first sample.

**Prior.** For the search, the predicted future is rotated from the psi frame into the frame of the state's
course CHI, in which every primitive's 20 samples are ``library.relative(state)[..., :3]`` (no rollout needed), and
compared with each of them by a weighted RMS distance over the 20 samples,
``d_a = sqrt(mean_t((dx^2 + dy^2 + w_z dz^2)))`` with ``w_z = PRIOR_Z_WEIGHT`` (9: one metre of altitude counts
like three of horizontal distance, since the vertical speeds separate primitives by only about 30 m RMS against
about 120 m for speed or turn). The prior is ``(1 - epsilon) softmax(-d / temperature_m) + epsilon / A``:
``temperature_m`` (default ``PRIOR_TEMPERATURE_M`` = 40 m) sets how sharply the prior prefers the primitive
closest to the prediction (a primitive 40 m RMS farther gets e^-1 of the weight), and ``epsilon`` (0.02) keeps
every primitive explorable.

**Checkpoints** are ``torch.save`` dictionaries of plain types and tensors (loadable with
``weights_only=True``): ``format``, ``algo``, ``model_args`` (the constructor arguments), ``state_dict``,
optionally ``discriminator_args`` / ``discriminator_state_dict`` (GoalGAIL) and ``metadata`` (training command,
data and seeds, epochs, per-epoch metrics). ``load_checkpoint`` rebuilds the model.
"""

from __future__ import annotations

import functools
import json
import math
import os
import pickle
import secrets
import warnings
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import Tensor, nn

from core import airfield
from core.errors import ConfigError, DataError
from core.kinematic import CHI
from planner.primitives import N_SAMPLES, PrimitiveLibrary, build_library

Array = NDArray[np.float64]

#: Samples of history the model reads (1 Hz, newest last): 11 s.
HISTORY_SAMPLES: Final = 11
#: Samples of future the model predicts (1 Hz, t = 1 .. 20 s after the newest history sample).
FUTURE_SAMPLES: Final = N_SAMPLES
#: Seconds over which the track heading psi (the model frame's +x) is measured.
HEADING_BASELINE_S: Final = 3
#: Below this horizontal chord (m) psi falls back to the state's course (or 0 for positions only).
MIN_CHORD_M: Final = 1.0
HORIZONTAL_SCALE_M: Final = 100.0
VERTICAL_SCALE_M: Final = 25.0
CONTEXT_XY_SCALE_M: Final = 5000.0
CONTEXT_Z_SCALE_M: Final = 300.0
#: Input channels per history sample: scaled offsets (3) and their 1 s differences (3).
HISTORY_CHANNELS: Final = 6
#: Context features: x, y, height above the field (scaled), cos psi, sin psi.
CONTEXT_DIM: Final = 5
N_GOALS: Final = airfield.N_GOALS

PRIOR_Z_WEIGHT: Final = 9.0
PRIOR_TEMPERATURE_M: Final = 40.0
PRIOR_EPSILON: Final = 0.02

CHECKPOINT_FORMAT: Final = 1
ALGOS: Final = ("bc", "goalgail")
#: Default weights shipped in planner/data, by algorithm.
DEFAULT_WEIGHTS: Final = {"bc": "bc.pt", "goalgail": "goalgail.pt"}

_SCALE: Final = np.array([HORIZONTAL_SCALE_M, HORIZONTAL_SCALE_M, VERTICAL_SCALE_M])


# --- features (numpy, vectorised over a batch) --------------------------------------------------------------


def pad_history(positions: ArrayLike) -> Array:
    """The last HISTORY_SAMPLES rows of ``positions`` (B, T, C), T >= 1, padded at the front by repeating the
    first row when T is shorter: (B, HISTORY_SAMPLES, C)."""
    p = np.asarray(positions, dtype=float)
    if p.ndim != 3 or p.shape[1] < 1:
        raise ValueError(f"histories must be (B, T >= 1, C), got shape {p.shape}")
    if p.shape[1] >= HISTORY_SAMPLES:
        return p[:, -HISTORY_SAMPLES:]
    pad = np.repeat(p[:, :1], HISTORY_SAMPLES - p.shape[1], axis=1)
    return np.concatenate([pad, p], axis=1)


@dataclass(frozen=True)
class Features:
    """Model inputs of a batch of B histories, numpy float32.

    history (B, HISTORY_CHANNELS, HISTORY_SAMPLES); context (B, CONTEXT_DIM); origin (B, 3) the newest position
    (m, runway frame); psi (B,) the model frame's heading (rad, course convention); cv_step (B, 3) the
    constant-velocity step per second in the model frame (m/s, unscaled)."""

    history: NDArray[np.float32]
    context: NDArray[np.float32]
    origin: Array
    psi: Array
    cv_step: Array


def track_heading(positions: Array, fallback: Array | None = None) -> Array:
    """psi (B,) rad: the course of the horizontal chord over the last HEADING_BASELINE_S samples of ``positions``
    (B, HISTORY_SAMPLES, >= 2); where that chord is shorter than MIN_CHORD_M, ``fallback`` (B,) or 0."""
    d = positions[:, -1, :2] - positions[:, -1 - HEADING_BASELINE_S, :2]
    psi = np.arctan2(d[:, 1], d[:, 0])
    short = np.hypot(d[:, 0], d[:, 1]) < MIN_CHORD_M
    if short.any():
        psi = np.where(short, 0.0 if fallback is None else fallback, psi)
    return psi


def featurize(histories: ArrayLike, fallback_heading: ArrayLike | None = None) -> Features:
    """Features of histories (B, T, >= 3): x, y, z in metres (runway frame, z MSL) in the first three columns,
    1 Hz, newest last, T >= 1. ``fallback_heading`` (B,) rad is used for psi where the positions give no chord;
    for state histories (B, T, 6) the course column CHI of the newest sample is the default fallback."""
    h = np.asarray(histories, dtype=float)
    if h.ndim != 3 or h.shape[-1] < 3 or h.shape[1] < 1:
        raise ValueError(f"histories must be (B, T >= 1, 3 or 6), got shape {h.shape}")
    if fallback_heading is None and h.shape[-1] > CHI:
        fallback_heading = h[:, -1, CHI]
    p = pad_history(h[..., :3])
    fb = None if fallback_heading is None else np.broadcast_to(np.asarray(fallback_heading, float), p.shape[:1])
    psi = track_heading(p, fb)
    origin = p[:, -1, :].copy()
    c, s = np.cos(psi)[:, None], np.sin(psi)[:, None]
    rel = p - origin[:, None, :]
    local = np.empty_like(rel)
    local[..., 0] = c * rel[..., 0] + s * rel[..., 1]
    local[..., 1] = -s * rel[..., 0] + c * rel[..., 1]
    local[..., 2] = rel[..., 2]
    scaled = local / _SCALE
    diff = np.zeros_like(scaled)
    diff[:, 1:] = scaled[:, 1:] - scaled[:, :-1]
    history = np.concatenate([scaled, diff], axis=-1).transpose(0, 2, 1)
    cv_step = -local[:, -1 - HEADING_BASELINE_S, :] / HEADING_BASELINE_S
    cx, cy = airfield.FIELD_CENTER_XY_M
    context = np.stack([(origin[:, 0] - cx) / CONTEXT_XY_SCALE_M, (origin[:, 1] - cy) / CONTEXT_XY_SCALE_M,
                        (origin[:, 2] - airfield.FIELD_ELEVATION_M) / CONTEXT_Z_SCALE_M, c[:, 0], s[:, 0]],
                       axis=-1)
    return Features(np.ascontiguousarray(history, dtype=np.float32), context.astype(np.float32), origin, psi,
                    cv_step)


def to_model_frame(future: ArrayLike, feats: Features) -> Array:
    """World positions (B, F, 3) m -> offsets (B, F, 3) m from ``feats.origin`` in the psi frame."""
    f = np.asarray(future, dtype=float) - feats.origin[:, None, :]
    c, s = np.cos(feats.psi)[:, None], np.sin(feats.psi)[:, None]
    out = np.empty_like(f)
    out[..., 0] = c * f[..., 0] + s * f[..., 1]
    out[..., 1] = -s * f[..., 0] + c * f[..., 1]
    out[..., 2] = f[..., 2]
    return out


def from_model_frame(local: ArrayLike, feats: Features) -> Array:
    """Offsets (B, F, 3) m in the psi frame -> world positions (B, F, 3) m (runway frame, z MSL)."""
    f = np.asarray(local, dtype=float)
    c, s = np.cos(feats.psi)[:, None], np.sin(feats.psi)[:, None]
    out = np.empty_like(f)
    out[..., 0] = c * f[..., 0] - s * f[..., 1]
    out[..., 1] = s * f[..., 0] + c * f[..., 1]
    out[..., 2] = f[..., 2]
    return out + feats.origin[:, None, :]


def constant_velocity_local(feats: Features) -> Array:
    """The constant-velocity extrapolation along the psi chord: (B, FUTURE_SAMPLES, 3) m in the psi frame."""
    t = np.arange(1, FUTURE_SAMPLES + 1, dtype=float)
    return feats.cv_step[:, None, :] * t[None, :, None]


def goal_indices(goals: ArrayLike | str | int, batch: int) -> NDArray[np.int64]:
    """Goal names or indices -> (batch,) int64 indices into airfield.GOAL_NAMES (a scalar is broadcast)."""
    if isinstance(goals, str):
        return np.full(batch, airfield.goal_index(goals), dtype=np.int64)
    g = np.asarray(goals)
    if g.dtype.kind in "US":
        g = np.array([airfield.goal_index(str(x)) for x in g.ravel()], dtype=np.int64)
    g = np.array(np.broadcast_to(g.astype(np.int64), (batch,)))
    if g.size and (g.min() < 0 or g.max() >= N_GOALS):
        raise ConfigError(f"goal indices must be in [0, {N_GOALS}), got {g.min()}..{g.max()}")
    return g


# --- networks ----------------------------------------------------------------------------------------------


class CausalConv1d(nn.Module):
    """1-D convolution that sees only the present and the past: (B, C_in, T) -> (B, C_out, T)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, dilation: int) -> None:
        super().__init__()
        self.left = (kernel - 1) * dilation
        self.conv = nn.Conv1d(c_in, c_out, kernel, dilation=dilation)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(nn.functional.pad(x, (self.left, 0)))


class TemporalBlock(nn.Module):
    """Two causal convolutions with ReLU and a residual connection (a 1x1 convolution when widths differ)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = CausalConv1d(c_in, c_out, kernel, dilation)
        self.conv2 = CausalConv1d(c_out, c_out, kernel, dilation)
        self.skip: nn.Module = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        y = torch.relu(self.conv1(x))
        y = self.conv2(y)
        return torch.relu(y + self.skip(x))


class TCN(nn.Module):
    """A stack of TemporalBlocks with dilations 1, 2, 4, ...: (B, C_in, T) -> (B, channels, T)."""

    def __init__(self, c_in: int, channels: int, levels: int, kernel: int) -> None:
        super().__init__()
        blocks = [TemporalBlock(c_in if i == 0 else channels, channels, kernel, 2**i) for i in range(levels)]
        self.net = nn.Sequential(*blocks)

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.net(x)
        return out


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


#: The largest value of each network size argument a model (or discriminator) may have: far above the defaults
#: (32 channels, 3-4 levels, kernel 3, 16-32 goal features, 128-256 hidden units), low enough that a checkpoint
#: bounds each size on its own; MAX_PARAMETERS bounds their product, checked on the meta device before the
#: network is allocated.
MAX_NETWORK_ARGS: Final = {"channels": 1024, "levels": 8, "kernel": 16, "goal_dim": 1024, "hidden": 4096}


def _check_network_args(what: str, args: Any) -> None:
    for name, most in MAX_NETWORK_ARGS.items():
        v = getattr(args, name)
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= most:
            raise ConfigError(f"{what} argument {name} must be a whole number from 1 to {most}, got {v!r}")


@dataclass(frozen=True)
class ModelArgs:
    """Constructor arguments of TrajectoryModel (stored in checkpoints). ``goal_input`` False makes the paper's
    behaviour cloning baseline: no goal vector, the goal is ignored (GoalGAIL's generator takes it)."""

    channels: int = 32
    levels: int = 3
    kernel: int = 3
    goal_dim: int = 32
    hidden: int = 256
    goal_input: bool = True

    def __post_init__(self) -> None:
        _check_network_args("model", self)
        if not isinstance(self.goal_input, bool):
            raise ConfigError(f"model argument goal_input must be true or false, got {self.goal_input!r}")
        if 1 + (self.kernel - 1) * (2**self.levels - 1) * 2 < HISTORY_SAMPLES:
            raise ConfigError(f"TCN receptive field shorter than {HISTORY_SAMPLES} samples: raise levels or kernel")


class TrajectoryModel(nn.Module):
    """The generator of both policies: (history (B, 6, 11), context (B, 5), goal (B,) int64) -> future offsets
    (B, 20, 3) in the psi frame, scaled (divide-by-HORIZONTAL/VERTICAL_SCALE_M units), as
    ``cv + decoder(...)`` where ``cv`` (B, 20, 3) is the scaled constant-velocity extrapolation."""

    def __init__(self, args: ModelArgs | None = None) -> None:
        super().__init__()
        self.args = args or ModelArgs()
        a = self.args
        self.encoder = TCN(HISTORY_CHANNELS, a.channels, a.levels, a.kernel)
        goal_dim = a.goal_dim if a.goal_input else 0
        self.goal_mlp = _mlp([N_GOALS, a.goal_dim, a.goal_dim]) if a.goal_input else None
        self.decoder = _mlp([a.channels + goal_dim + CONTEXT_DIM, a.hidden, a.hidden, FUTURE_SAMPLES * 3])
        # Start as the constant-velocity extrapolation: the last layer's output is a correction.
        last = self.decoder[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def goal_features(self, goal: Tensor) -> Tensor:
        """goal (B,) int64 -> (B, goal_dim) through the goal MLP of the one-hot; (B, 0) without a goal input."""
        if self.goal_mlp is None:
            return torch.zeros((goal.shape[0], 0), dtype=torch.float32)
        onehot = nn.functional.one_hot(goal, N_GOALS).to(torch.float32)
        out: Tensor = self.goal_mlp(onehot)
        return out

    def forward(self, history: Tensor, context: Tensor, goal: Tensor, cv: Tensor) -> Tensor:
        enc = self.encoder(history)[:, :, -1]
        z = torch.cat([enc, self.goal_features(goal), context], dim=-1)
        out: Tensor = self.decoder(z).view(-1, FUTURE_SAMPLES, 3) + cv
        return out


@dataclass(frozen=True)
class DiscriminatorArgs:
    """Constructor arguments of Discriminator (stored in GoalGAIL checkpoints)."""

    channels: int = 32
    levels: int = 4
    kernel: int = 3
    goal_dim: int = 16
    hidden: int = 128

    def __post_init__(self) -> None:
        _check_network_args("discriminator", self)


class Discriminator(nn.Module):
    """Goal-conditioned discriminator: (history (B, 6, 11), future (B, 20, 3) scaled psi-frame offsets, context
    (B, 5), goal (B,)) -> logit (B,) that the triple is an expert's. It reads the 31-sample trajectory
    (history offsets then future, with 1 s differences) with its own TCN, mean-pooled over time."""

    def __init__(self, args: DiscriminatorArgs | None = None) -> None:
        super().__init__()
        self.args = args or DiscriminatorArgs()
        a = self.args
        self.encoder = TCN(HISTORY_CHANNELS, a.channels, a.levels, a.kernel)
        self.goal_mlp = _mlp([N_GOALS, a.goal_dim, a.goal_dim])
        self.head = _mlp([2 * a.channels + a.goal_dim + CONTEXT_DIM, a.hidden, a.hidden, 1])

    def forward(self, history: Tensor, future: Tensor, context: Tensor, goal: Tensor) -> Tensor:
        pos = torch.cat([history[:, :3, :], future.transpose(1, 2)], dim=-1)  # (B, 3, 31)
        diff = torch.cat([torch.zeros_like(pos[:, :, :1]), pos[:, :, 1:] - pos[:, :, :-1]], dim=-1)
        feats = self.encoder(torch.cat([pos, diff], dim=1))
        pooled = torch.cat([feats.mean(dim=-1), feats[:, :, -1]], dim=-1)
        onehot = nn.functional.one_hot(goal, N_GOALS).to(torch.float32)
        out: Tensor = self.head(torch.cat([pooled, self.goal_mlp(onehot), context], dim=-1))
        return out[:, 0]


def scaled_cv(feats: Features) -> NDArray[np.float32]:
    """The constant-velocity extrapolation (B, 20, 3) in the model's scaled units, float32."""
    return (constant_velocity_local(feats) / _SCALE).astype(np.float32)


def scale_future(local: ArrayLike) -> NDArray[np.float32]:
    """psi-frame offsets (..., 3) m -> the model's scaled units, float32."""
    return (np.asarray(local, dtype=float) / _SCALE).astype(np.float32)


def unscale_future(scaled: ArrayLike) -> Array:
    """The model's scaled units (..., 3) -> psi-frame offsets in metres."""
    return np.asarray(scaled, dtype=float) * _SCALE


# --- the policy --------------------------------------------------------------------------------------------


@dataclass
class Checkpoint:
    """A loaded checkpoint: the model rebuilt, and what was stored beside it."""

    algo: str
    model: TrajectoryModel
    metadata: dict[str, Any] = field(default_factory=dict)
    discriminator: Discriminator | None = None


class LearnedPolicy:
    """A trained TrajectoryModel as the search's policy (``planner.policy.Policy``).

    ``predict(history, goal)`` gives the predicted future positions; ``prior(histories, scenario)`` the prior
    over the primitives (see the module docstring for the distance and the softmax). Everything runs on the CPU
    in eval mode without autograd; numpy in, numpy out."""

    def __init__(self, model: TrajectoryModel, name: str, library: PrimitiveLibrary | None = None,
                 temperature_m: float = PRIOR_TEMPERATURE_M, z_weight: float = PRIOR_Z_WEIGHT,
                 epsilon: float = PRIOR_EPSILON, metadata: dict[str, Any] | None = None) -> None:
        if not (math.isfinite(temperature_m) and temperature_m > 0):
            raise ConfigError(f"prior temperature must be a positive number of metres, got {temperature_m!r}")
        if not (math.isfinite(z_weight) and z_weight >= 0):
            raise ConfigError(f"prior altitude weight must be >= 0, got {z_weight!r}")
        if not 0.0 <= epsilon <= 1.0:
            raise ConfigError(f"prior epsilon must be in [0, 1], got {epsilon!r}")
        self.model = model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.name = name
        self.library = library or build_library()
        self.temperature_m = float(temperature_m)
        self.z_weight = float(z_weight)
        self.epsilon = float(epsilon)
        self.metadata = dict(metadata or {})
        if self.library.rel_samples.shape[1] != FUTURE_SAMPLES:
            raise ConfigError(f"the library's primitives have {self.library.rel_samples.shape[1]} samples; the "
                              f"model predicts {FUTURE_SAMPLES}")

    def predict_local(self, histories: ArrayLike, goals: ArrayLike | str | int) -> tuple[Array, Features]:
        """Predicted futures (B, 20, 3) m in the psi frame (offsets from the newest position), and the features."""
        feats = featurize(histories)
        g = goal_indices(goals, feats.psi.shape[0])
        with torch.inference_mode():
            out = self.model(torch.from_numpy(feats.history), torch.from_numpy(feats.context),
                             torch.from_numpy(g), torch.from_numpy(scaled_cv(feats)))
        return unscale_future(out.numpy()), feats

    def predict_batch(self, histories: ArrayLike, goals: ArrayLike | str | int) -> Array:
        """Predicted future positions (B, 20, 3) m, runway frame (z MSL), at t = 1 .. 20 s after the newest sample
        of each history (B, T, 3 or 6); ``goals`` a name, an index or (B,) of either."""
        local, feats = self.predict_local(histories, goals)
        return from_model_frame(local, feats)

    def predict(self, history: ArrayLike, goal: str | int) -> Array:
        """Predicted future positions (20, 3) m (runway frame, z MSL) after ``history`` (T, 3 or 6), T >= 1."""
        h = np.asarray(history, dtype=float)
        if h.ndim != 2:
            raise ValueError(f"history must be (T, 3 or 6), got shape {h.shape}")
        return self.predict_batch(h[None], goal)[0]

    def prior_for_goal(self, histories: ArrayLike, goals: ArrayLike | str | int,
                       relative: Array | None = None) -> Array:
        """Prior (B, A) over the library's primitives after histories (B, T, 6) (state layout; CHI is the
        course the primitives start from) for ``goals``; ``relative``: the library's ``relative`` samples from
        the histories' last states, when the caller has them."""
        h = np.asarray(histories, dtype=float)
        if h.ndim != 3 or h.shape[-1] <= CHI:
            raise ValueError(f"histories must be (B, T, 6) states, got shape {h.shape}")
        local, feats = self.predict_local(h, goals)
        # psi frame -> frame of the state's course CHI (where the primitives' samples live).
        delta = feats.psi - h[:, -1, CHI]
        c, s = np.cos(delta)[:, None], np.sin(delta)[:, None]
        px = c * local[..., 0] - s * local[..., 1]
        py = s * local[..., 0] + c * local[..., 1]
        rel = self.library.relative(h[:, -1, :]) if relative is None else relative  # (A, 20, 6) or (B, A, 20, 6)
        if rel.ndim == 3:
            rel = rel[None]
        dx = px[:, None, :] - rel[..., 0]
        dy = py[:, None, :] - rel[..., 1]
        dz = local[:, None, :, 2] - rel[..., 2]
        d = np.sqrt(np.mean(dx * dx + dy * dy + self.z_weight * dz * dz, axis=-1))  # (B, A) m
        logits = -(d - d.min(axis=1, keepdims=True)) / self.temperature_m
        p = np.exp(logits)
        p /= p.sum(axis=1, keepdims=True)
        return (1.0 - self.epsilon) * p + self.epsilon / p.shape[1]

    def prior(self, histories: Array, scenario: airfield.Scenario, ends: Array | None = None,
              relative: Array | None = None) -> Array:
        """``planner.policy.Policy``: prior (B, A) after histories (B, T, 6) for the scenario's goal."""
        return self.prior_for_goal(histories, scenario.goal_index, relative)


# --- checkpoints -------------------------------------------------------------------------------------------


def save_checkpoint(path: str | Path, algo: str, model: TrajectoryModel, metadata: dict[str, Any] | None = None,
                    discriminator: Discriminator | None = None) -> Path:
    """Write a checkpoint (see the module docstring) to ``path``; returns the path."""
    if algo not in ALGOS:
        raise ConfigError(f"unknown algorithm {algo!r}; choose {' or '.join(ALGOS)}")
    blob: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "algo": algo,
        "model_args": asdict(model.args),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        # JSON round trip: plain types only (a TorchVersion, say, would not load with weights_only=True).
        "metadata": json.loads(json.dumps(metadata or {})),
    }
    if discriminator is not None:
        blob["discriminator_args"] = asdict(discriminator.args)
        blob["discriminator_state_dict"] = {k: v.detach().cpu().clone()
                                            for k, v in discriminator.state_dict().items()}
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    # Written beside the target and renamed over it, so that a failure (a full disk, a kill) leaves no half file.
    tmp = p.with_name(f".{p.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with tmp.open("xb") as fh:
            torch.save(blob, fh)
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return p


def _first_sentence(exc: BaseException) -> str:
    """The first sentence of an exception's message (torch's run over several lines and paragraphs)."""
    text = " ".join(str(exc).split())
    for stop in (". ", "; "):
        if stop in text:
            text = text[: text.index(stop)]
    text = text.rstrip(".")
    return text[:200] if text else type(exc).__name__


def _torch_load(source: Any, label: str) -> Any:
    """``torch.load`` with ``weights_only=True``: tensors and plain data only, so that no code in the file runs
    (an explicit ``weights_only=True`` is not overridden by TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. "Detected pickle protocol 4": the file is refused or read anyway
            return torch.load(source, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ConfigError(f"{label}: no such checkpoint file") from None
    except pickle.UnpicklingError as exc:
        if "GLOBAL" in str(exc) or "global" in str(exc):
            raise DataError(f"{label}: not a policy checkpoint: it holds objects other than tensors and plain data, "
                            "which are not loaded because loading them could run code") from None
        raise DataError(f"{label}: not a policy checkpoint (not a readable PyTorch file: "
                        f"{_first_sentence(exc)})") from None
    except EOFError:
        raise DataError(f"{label}: not a policy checkpoint (the file is empty or ends early)") from None
    except (MemoryError, RecursionError) as exc:
        raise DataError(f"{label}: not a policy checkpoint (it cannot be read: {type(exc).__name__})") from None
    except Exception as exc:  # torch raises zip, runtime and value errors for a file that is not a checkpoint
        raise DataError(f"{label}: not a policy checkpoint (a damaged or foreign file: "
                        f"{_first_sentence(exc)})") from None


def _check_state_dict(label: str, what: str, state: Any, module: nn.Module) -> None:
    """DataError unless ``state`` holds exactly ``module``'s tensors, with its shapes, as finite floats."""
    if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
        raise DataError(f"{label}: the {what} weights must be a table of named tensors")
    want = module.state_dict()
    missing = [k for k in want if k not in state]
    extra = [k for k in state if k not in want]
    if missing or extra:
        which = f"it lacks the weight {missing[0]}" if missing else f"it has an unknown weight {extra[0]}"
        raise DataError(f"{label}: the checkpoint does not match the {what} ({which})")
    for name, ref in want.items():
        got = state[name]
        if not isinstance(got, torch.Tensor) or not got.is_floating_point():
            raise DataError(f"{label}: the {what} weight {name} is not a tensor of floats")
        if tuple(got.shape) != tuple(ref.shape):
            raise DataError(f"{label}: the checkpoint does not match the {what} (its weight {name} has shape "
                            f"{tuple(got.shape)}, the {what}'s {tuple(ref.shape)})")
        if not bool(torch.isfinite(got).all()):
            raise DataError(f"{label}: the {what} weight {name} holds a NaN or an infinity")


def _network_args(label: str, what: str, kind: type[Any], args: Any) -> Any:
    if not isinstance(args, dict) or not all(isinstance(k, str) for k in args):
        raise DataError(f"{label}: the {what} arguments must be a table of named values")
    try:
        return kind(**args)
    except TypeError:
        raise DataError(f"{label}: unknown {what} argument(s) {', '.join(sorted(args))} "
                        f"(expected {', '.join(kind.__dataclass_fields__)})") from None
    except ConfigError as exc:
        raise DataError(f"{label}: {exc}") from None


#: The most parameters a checkpoint's network may have (80 MB of float32; the shipped ones have under 1 % of it).
MAX_PARAMETERS: Final = 20_000_000


def _probe(label: str, what: str, kind: Any, args: Any) -> nn.Module:
    """The network ``kind(args)`` built on the meta device (shapes, no memory), to check the checkpoint's size
    and weights against before anything is allocated; DataError above MAX_PARAMETERS."""
    with torch.device("meta"):
        probe = kind(args)
    n = sum(p.numel() for p in probe.parameters())
    if n > MAX_PARAMETERS:
        raise DataError(f"{label}: the {what} would have {n:,} parameters, more than the {MAX_PARAMETERS:,} allowed")
    return probe


def _load_blob(source: Any, label: str) -> Checkpoint:
    blob = _torch_load(source, label)
    if (not isinstance(blob, dict) or type(blob.get("format")) is not int or blob["format"] != CHECKPOINT_FORMAT
            or not isinstance(blob.get("algo"), str) or blob["algo"] not in ALGOS):
        raise DataError(f"{label}: not a policy checkpoint of format {CHECKPOINT_FORMAT} "
                        f"(expected keys format, algo, model_args, state_dict)")
    metadata = blob.get("metadata", {})
    if not isinstance(metadata, dict):
        raise DataError(f"{label}: the checkpoint's metadata must be a table, got {type(metadata).__name__}")
    model_args = _network_args(label, "model", ModelArgs, blob.get("model_args"))
    _check_state_dict(label, "model", blob.get("state_dict"), _probe(label, "model", TrajectoryModel, model_args))
    model = TrajectoryModel(model_args)
    model.load_state_dict(blob["state_dict"])
    disc = None
    if "discriminator_state_dict" in blob or "discriminator_args" in blob:
        disc_args = _network_args(label, "discriminator", DiscriminatorArgs, blob.get("discriminator_args"))
        _check_state_dict(label, "discriminator", blob.get("discriminator_state_dict"),
                          _probe(label, "discriminator", Discriminator, disc_args))
        disc = Discriminator(disc_args)
        disc.load_state_dict(blob["discriminator_state_dict"])
    return Checkpoint(str(blob["algo"]), model.eval(), dict(metadata), disc)


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read a checkpoint and rebuild its model(s); ConfigError for a missing file, DataError for a bad one (a
    truncated, damaged or foreign file, one that holds objects other than tensors and plain data, weights that do
    not fit the model or are not finite, network sizes beyond MAX_NETWORK_ARGS)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: no such checkpoint file")
    try:
        fh = p.open("rb")
    except OSError as exc:
        raise DataError(f"{p}: cannot read the checkpoint ({exc.strerror or exc})") from None
    with fh:
        return _load_blob(fh, str(p))


def load_default_checkpoint(algo: str) -> Checkpoint:
    """The default weights of ``algo`` ("bc" or "goalgail") shipped in ``planner/data``; read once per process
    (the model is shared by every policy built from it: policies only run it for inference)."""
    if algo not in DEFAULT_WEIGHTS:
        raise ConfigError(f"unknown algorithm {algo!r}; choose {' or '.join(ALGOS)}")
    return _default_checkpoint(algo)


@functools.cache
def _default_checkpoint(algo: str) -> Checkpoint:
    if algo not in DEFAULT_WEIGHTS:
        raise ConfigError(f"unknown algorithm {algo!r}; choose {' or '.join(ALGOS)}")
    res = resources.files("planner.data").joinpath(DEFAULT_WEIGHTS[algo])
    if not res.is_file():
        raise ConfigError(f"the default {algo} weights are missing from the package (planner/data/"
                          f"{DEFAULT_WEIGHTS[algo]}); train them with `python -m app train --algo {algo}`")
    with res.open("rb") as fh:
        return _load_blob(fh, f"planner/data/{DEFAULT_WEIGHTS[algo]}")


#: The torch release the policies run on (recorded in checkpoints' metadata).
TORCH_VERSION: Final = str(torch.__version__)


def set_threads(threads: int) -> None:
    """How many threads torch may use: the policies' batches are small (<= 8 histories), where more threads only
    add overhead, and evaluation runs several processes on a shared machine."""
    if not (isinstance(threads, int) and threads >= 1):
        raise ConfigError(f"threads must be a whole number >= 1, got {threads!r}")
    torch.set_num_threads(threads)


def load_policy(spec: str, library: PrimitiveLibrary | None = None, **prior_options: Any) -> LearnedPolicy:
    """A LearnedPolicy from "bc" / "goalgail" (the shipped default weights) or a checkpoint path.

    ``prior_options`` go to LearnedPolicy (temperature_m, z_weight, epsilon). The policy's name is the
    algorithm for the default weights, else ``"<algo>:<file name>"``."""
    if spec in ALGOS:
        ck = load_default_checkpoint(spec)
        name = spec
    else:
        ck = load_checkpoint(spec)
        name = f"{ck.algo}:{Path(spec).name}"
    return LearnedPolicy(ck.model, name, library, metadata=ck.metadata, **prior_options)
