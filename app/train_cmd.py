"""`python -m app train --algo {bc,goalgail} [--data DIR] [--out PATH] [--epochs N] [--seed N] [--json]`.

Data: ``--data DIR`` is a directory tree of TrajAir scenes; when it holds a ``train`` subtree (TrajAir's
``processed_data/train`` layout, directly or under ``processed_data``) only that is used, so its ``test``
scenes stay held out. Without ``--data``, the embedded default demonstration set (``planner.demos``,
generated on first use into the cache directory) is used, its ``train`` split. A seeded VAL_FRACTION of the
training scene files is held out for the per-epoch validation metrics.

The checkpoint records the command line that reproduces it, the data, the seeds, the configuration and the
metrics of every epoch.
"""

from __future__ import annotations

import datetime
import logging
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from app.output import EXIT_OK, print_json
from app.setup import cache_dir, ensure_writable
from core.errors import ConfigError
from planner.demos import store
from planner.demos.tracks import read_tracks

log = logging.getLogger(__name__)

#: Share of the training scene files held out for validation, and the stride between windows (s).
VAL_FRACTION: Final = 0.15
WINDOW_STRIDE: Final = 2
#: Epochs when --epochs is not given, by algorithm (what the shipped weights were trained with).
DEFAULT_EPOCHS: Final = {"bc": 30, "goalgail": 30}
#: Threads torch may use (the machine is shared and the batches are small).
TORCH_THREADS: Final = 2


def training_root(data: str) -> Path:
    """The directory whose scenes are trained on: ``DIR/processed_data/train``, ``DIR/train`` or ``DIR``."""
    p = Path(data)
    if not p.exists():
        raise ConfigError(f"{data}: no such file or directory")
    for sub in (p / "processed_data" / "train", p / "train"):
        if sub.is_dir():
            return sub
    return p


@dataclass(frozen=True)
class TrainOptions:
    """What ``train`` was asked: ``algo`` ("bc" or "goalgail"), ``data`` a directory of TrajAir scenes (None: the
    embedded set), ``out`` the checkpoint (None: runs/<algo>.pt), ``epochs`` (None: DEFAULT_EPOCHS), ``seed``,
    ``json``."""

    algo: str
    data: str | None = None
    out: str | None = None
    epochs: int | None = None
    seed: int = 0
    json: bool = False

    def __post_init__(self) -> None:
        if self.algo not in DEFAULT_EPOCHS:
            raise ConfigError(f"unknown algorithm {self.algo!r}; choose {' or '.join(DEFAULT_EPOCHS)}")
        if self.epochs is not None and self.epochs < 1:
            raise ConfigError(f"--epochs must be at least 1, got {self.epochs}")


def command_line(options: TrainOptions, out: Path, epochs: int) -> str:
    parts = ["python", "-m", "app", "train", "--algo", options.algo]
    if options.data:
        parts += ["--data", str(options.data)]
    parts += ["--out", str(out), "--epochs", str(epochs), "--seed", str(options.seed)]
    return shlex.join(parts)


def run_train(args: TrainOptions) -> int:
    """The ``train`` command: returns the exit code (0)."""
    from tqdm import tqdm

    from planner.learned import TORCH_VERSION, save_checkpoint, set_threads
    from planner.train import TrainConfig, train, windows_from_tracks

    set_threads(TORCH_THREADS)
    epochs = args.epochs or DEFAULT_EPOCHS[args.algo]
    out = Path(args.out) if args.out else Path("runs") / f"{args.algo}.pt"
    ensure_writable(out, "checkpoint")  # fail now rather than after the training
    data_meta: dict[str, Any]
    if args.data:
        root = training_root(args.data)
        tracks = read_tracks(root)
        data_meta = {"source": str(args.data), "scenes": str(root), "data_seed": None}
    else:
        bar = tqdm(total=3 * store.DEFAULT_DAYS, desc="demonstrations", unit="step", file=sys.stderr,
                   disable=None, leave=False)
        demo = store.default_demos(cache_dir(), progress=lambda done, total: bar.update(done - bar.n))
        bar.close()
        tracks = demo.tracks("train")
        data_meta = {"source": "embedded default set", "name": store.default_demos_name(), "split": "train",
                     "data_seed": demo.seed, "days": demo.days, "generator_version": store.GENERATOR_VERSION}
    config = TrainConfig(algo=args.algo, epochs=epochs, seed=args.seed, val_fraction=VAL_FRACTION)
    train_w, val_w = windows_from_tracks(tracks, config.val_fraction, args.seed, stride=WINDOW_STRIDE)
    steps = -(-len(train_w) // config.batch_size) * epochs
    bar = tqdm(total=steps, desc=f"training {args.algo}", unit="step", file=sys.stderr, disable=None)

    def on_epoch(m: dict[str, float]) -> None:
        text = (f"epoch {int(m['epoch'])}/{epochs}: loss {m['train_loss']:.4f}, "
                f"val ADE {m['val_ade_m']:.1f} m, FDE {m['val_fde_m']:.1f} m")
        if "disc_loss" in m:
            text += (f", discriminator loss {m['disc_loss']:.3f}, accuracy {m['disc_acc']:.3f} "
                     f"(val {m['val_disc_acc']:.3f})")
        tqdm.write(text, file=sys.stderr)

    result = train(train_w, val_w, config, on_step=lambda: bar.update(1), on_epoch=on_epoch)
    bar.close()
    last = result.epochs[-1]
    metadata = {
        "command": command_line(args, out, epochs),
        "data": data_meta,
        "seed": args.seed,
        "split": {"by": "scene file", "val_fraction": VAL_FRACTION, "seed": args.seed, "stride_s": WINDOW_STRIDE},
        "epochs": epochs,
        "config": config.to_dict(),
        "train_windows": result.n_train,
        "val_windows": result.n_val,
        "metrics": result.epochs,
        "baselines": result.baselines,
        "torch": TORCH_VERSION,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    save_checkpoint(out, args.algo, result.model, metadata, result.discriminator)
    best_cv = min(result.baselines["cv_last_step_ade_m"], result.baselines["cv_chord_ade_m"])
    summary = {
        "algo": args.algo,
        "out": str(out),
        "epochs": epochs,
        "train_windows": result.n_train,
        "val_windows": result.n_val,
        "val_ade_m": last["val_ade_m"],
        "val_fde_m": last["val_fde_m"],
        "cv_ade_m": best_cv,
        "ade_ratio_vs_cv": last["val_ade_m"] / best_cv,
    }
    if "disc_acc" in last:
        summary["disc_loss"] = last["disc_loss"]
        summary["disc_acc"] = last["disc_acc"]
    if args.json:
        print_json(summary)
    else:
        print(f"{args.algo}: wrote {out} ({result.n_train} training windows, {result.n_val} validation); "
              f"validation ADE {last['val_ade_m']:.1f} m, FDE {last['val_fde_m']:.1f} m, "
              f"constant velocity ADE {best_cv:.1f} m (ratio {summary['ade_ratio_vs_cv']:.2f})")
    return EXIT_OK
