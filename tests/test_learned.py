"""Learned policies: features, the prior over primitives, goal conditioning, GoalGAIL's loss, training, checkpoints
and the app wiring. Tiny models trained for a few steps; the shipped weights are only loaded."""

from __future__ import annotations

import math
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from core import airfield, units
from core.errors import ConfigError, DataError
from core.kinematic import CHI, VS, V, X, Z
from planner.demos import store
from planner.demos.tracks import split_tracks
from planner.demos.windows import Windows
from planner.learned import (
    FUTURE_SAMPLES,
    HISTORY_SAMPLES,
    PRIOR_EPSILON,
    Discriminator,
    DiscriminatorArgs,
    LearnedPolicy,
    ModelArgs,
    TrajectoryModel,
    featurize,
    load_checkpoint,
    load_policy,
    pad_history,
    save_checkpoint,
)
from planner.primitives import build_library
from planner.train import (
    TrainConfig,
    constant_velocity_predictions,
    discriminator_loss,
    generator_loss,
    prepare,
    train,
    windows_from_tracks,
)

LIB = build_library()
TINY = ModelArgs(channels=8, levels=3, kernel=3, goal_dim=8, hidden=32)
TINY_D = DiscriminatorArgs(channels=8, levels=3, kernel=3, goal_dim=4, hidden=16)


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def learned_demo(tmp_path_factory: pytest.TempPathFactory) -> store.DemoSet:
    """Two days of generated traffic (about a second to generate)."""
    return store.generate_demos(tmp_path_factory.mktemp("demos"), days=2, seed=3)


def _flown(state: np.ndarray, action: str, seconds: int) -> np.ndarray:
    """States (seconds + 1, 6) flying one primitive (repeated) from ``state``, including the start."""
    out = [state[None, :]]
    while sum(len(o) for o in out) < seconds + 1:
        out.append(LIB.rollout_one(out[-1][-1], LIB.index(action)))
    return np.concatenate(out)[: seconds + 1]


def _state(x: float = 2000.0, y: float = -3000.0, z: float = airfield.PATTERN_ALTITUDE_M_MSL,
           chi: float = 0.7, v: float = 40.0) -> np.ndarray:
    return np.array([x, y, z, chi, v, 0.0])


def _goal_windows(n: int, seed: int) -> Windows:
    """Windows where only the goal decides the future: straight 11 s histories from random states, then 20 s
    of a left 90-degree turn for goal N, a right one for goal S."""
    rng = np.random.default_rng(seed)
    hist, fut, goal = [], [], []
    for i in range(n):
        s = _state(rng.uniform(-4000, 4000), rng.uniform(-4000, 4000), chi=rng.uniform(-math.pi, math.pi))
        h = _flown(s, "70kt/0fpm/S0", HISTORY_SAMPLES - 1)
        g = i % 2
        f = LIB.rollout_one(h[-1], LIB.index("70kt/0fpm/L90" if g == 0 else "70kt/0fpm/R90"))
        hist.append(h[:, :3])
        fut.append(f[:, :3])
        goal.append(airfield.GOAL_N if g == 0 else airfield.GOAL_S)
    return Windows(np.array(hist, np.float32), np.array(fut, np.float32), np.array(goal, np.int64),
                   np.zeros((n, 2), np.float32), np.arange(n, dtype=np.int64), np.zeros(n))


# --- features and the prior --------------------------------------------------------------------------------


def test_features_do_not_depend_on_where_or_which_way_the_aircraft_flies() -> None:
    h = _flown(_state(chi=0.3), "90kt/+500fpm/L45", 10)
    rot = 1.1
    c, s = math.cos(rot), math.sin(rot)
    h2 = h.copy()
    h2[:, 0] = 500.0 + c * h[:, 0] - s * h[:, 1]
    h2[:, 1] = -800.0 + s * h[:, 0] + c * h[:, 1]
    h2[:, CHI] += rot
    f1, f2 = featurize(h[None]), featurize(h2[None])
    np.testing.assert_allclose(f1.history, f2.history, atol=1e-5)
    np.testing.assert_allclose(f1.cv_step, f2.cv_step, atol=1e-6)
    assert math.remainder(f2.psi[0] - f1.psi[0] - rot, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    assert not np.allclose(f1.context, f2.context)  # where the aircraft is stays known to the decoder


def test_short_histories_are_padded_by_repeating_the_first_sample() -> None:
    h = _flown(_state(), "70kt/0fpm/S0", 3)  # 4 samples
    p = pad_history(h[None])
    assert p.shape == (1, HISTORY_SAMPLES, 6)
    np.testing.assert_array_equal(p[0, : HISTORY_SAMPLES - 4], np.repeat(h[:1], HISTORY_SAMPLES - 4, axis=0))
    np.testing.assert_array_equal(p[0, -4:], h)
    one = featurize(h[None, :1])  # one sample: no chord, the heading is the state's course
    assert one.psi[0] == pytest.approx(h[0, CHI])
    np.testing.assert_array_equal(one.cv_step, 0.0)


@pytest.mark.parametrize("action", ["70kt/0fpm/S0", "90kt/0fpm/S0", "70kt/+500fpm/S0", "90kt/-500fpm/S0"])
def test_untrained_model_extrapolates_and_the_prior_picks_the_matching_primitive(action: str) -> None:
    # The decoder's last layer starts at zero, so an untrained model is the constant-velocity extrapolation.
    policy = LearnedPolicy(TrajectoryModel(TINY), "test", LIB)
    h = _flown(_state(chi=-2.0), action, 15)
    future = policy.predict(h, "R26")
    np.testing.assert_allclose(future, constant_velocity_predictions(h[None, -HISTORY_SAMPLES:, :3])["chord"][0],
                               atol=1e-3)
    true_future = LIB.rollout_one(h[-1], LIB.index(action))[:, :3]
    np.testing.assert_allclose(future, true_future, atol=0.05)
    prior = policy.prior(h[None], airfield.Scenario("SW", "R26"))
    assert prior.shape == (1, LIB.n_actions)
    assert LIB.names[int(np.argmax(prior[0]))] == action
    assert prior[0].max() > 0.2


def test_prior_is_batched_normalised_and_keeps_every_primitive() -> None:
    torch.manual_seed(0)
    model = TrajectoryModel(TINY)
    for p in model.decoder[-1].parameters():
        torch.nn.init.normal_(p, std=0.3)  # a model that does not merely extrapolate
    policy = LearnedPolicy(model, "test", LIB)
    actions = ["70kt/0fpm/L45", "90kt/-500fpm/R90", "70kt/+500fpm/S0", "90kt/0fpm/L90", "70kt/-500fpm/R45"]
    hs = np.stack([_flown(_state(x=300.0 * k, chi=0.5 * k), a, 19) for k, a in enumerate(actions)])  # (5, 20, 6)
    scen = airfield.Scenario("R08", "N")
    batch = policy.prior(hs, scen)
    assert batch.shape == (5, LIB.n_actions)
    np.testing.assert_allclose(batch.sum(axis=1), 1.0, atol=1e-12)
    assert batch.min() >= PRIOR_EPSILON / LIB.n_actions
    for k in range(5):
        np.testing.assert_allclose(policy.prior(hs[k : k + 1], scen)[0], batch[k], atol=1e-6)
    short = policy.prior(hs[:, -1:], scen)  # the root of a first decision: one sample
    assert np.isfinite(short).all() and short.shape == (5, LIB.n_actions)


def test_the_goal_reaches_the_decoder_and_changes_prediction_and_prior() -> None:
    data = _goal_windows(256, seed=0)
    val = _goal_windows(32, seed=1)
    res = train(data, val, TrainConfig(algo="bc", epochs=15, batch_size=32, seed=0, short_fraction=0.0,
                                       model=ModelArgs(channels=8, goal_dim=16, hidden=64, goal_input=True)))
    assert res.epochs[-1]["val_ade_m"] < 0.5 * res.baselines["cv_chord_ade_m"]
    policy = LearnedPolicy(res.model, "test", LIB)
    h = _flown(_state(x=-1500.0, y=2500.0, chi=2.5), "70kt/0fpm/S0", 10)
    left, right = policy.predict(h, "N"), policy.predict(h, "S")
    # lateral offset of the end point from the track, in the aircraft's frame (left positive)
    lat = [float(-math.sin(h[-1, CHI]) * (f[-1, 0] - h[-1, 0]) + math.cos(h[-1, CHI]) * (f[-1, 1] - h[-1, 1]))
           for f in (left, right)]
    assert lat[0] > 150.0 and lat[1] < -150.0
    pn = policy.prior(h[None], airfield.Scenario("R08", "N"))[0]
    ps = policy.prior(h[None], airfield.Scenario("R08", "S"))[0]
    assert LIB.names[int(np.argmax(pn))] == "70kt/0fpm/L90"
    assert LIB.names[int(np.argmax(ps))] == "70kt/0fpm/R90"


@pytest.mark.parametrize("bad", [{"disc_lr": 0.0}, {"disc_lr": float("nan")}, {"lr": -1.0}, {"adv_weight": -0.1},
                                 {"short_fraction": 1.0}, {"epochs": 0}, {"algo": "ppo"}])
def test_a_bad_training_config_is_refused(bad: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        TrainConfig(**bad)  # type: ignore[arg-type]
    TrainConfig(disc_lr=None)  # None: the generator's rate


def test_bc_has_no_goal_input_and_goalgail_has_one() -> None:
    """The paper's BC baseline ignores the goal (no goal vector); GoalGAIL's generator takes it."""
    assert TrainConfig(algo="bc").model_args.goal_input is False
    assert TrainConfig(algo="goalgail").model_args.goal_input is True
    model = TrajectoryModel(ModelArgs(channels=8, goal_dim=8, hidden=32, goal_input=False))
    assert model.goal_mlp is None and sum(p.numel() for p in model.parameters()) < sum(
        p.numel() for p in TrajectoryModel(ModelArgs(channels=8, goal_dim=8, hidden=32)).parameters())
    torch.nn.init.normal_(model.decoder[-1].weight)  # so that the decoder is not the constant-velocity start
    policy = LearnedPolicy(model, "bc-test", LIB)
    h = _flown(_state(x=-1500.0, y=2500.0, chi=2.5), "70kt/0fpm/S0", 10)
    np.testing.assert_array_equal(policy.predict(h, "N"), policy.predict(h, "S"))
    bc = load_policy("bc", LIB)
    assert bc.model.args.goal_input is False
    np.testing.assert_array_equal(bc.predict(h, "N"), bc.predict(h, "R26"))


@pytest.mark.parametrize("algo", ["goalgail"])
def test_shipped_weights_condition_on_the_goal(algo: str) -> None:
    policy = load_policy(algo, LIB)
    # Climbing out of runway 26 at 1200 ft above the field, past its departure end, heading west-south-west.
    s = airfield.start_state("R26")
    s[X] -= 1000.0
    s[Z] = airfield.FIELD_ELEVATION_M + 1200 * units.FT_TO_M
    s[VS] = 2.54
    s[V] = 36.0
    h = _flown(s, "70kt/+500fpm/S0", 10)
    north, south = policy.predict(h, "N"), policy.predict(h, "S")
    assert h[-1, X] < 0.0
    assert np.linalg.norm(north[-1] - south[-1]) > 150.0
    assert north[-1, 1] > south[-1, 1] + 150.0  # the northbound departure ends up north of the southbound one
    pn = policy.prior(h[None], airfield.Scenario("R26", "N"))[0]
    ps = policy.prior(h[None], airfield.Scenario("R26", "S"))[0]
    assert 0.5 * np.abs(pn - ps).sum() > 0.2  # total variation distance


# --- GoalGAIL ------------------------------------------------------------------------------------------------


def test_generator_loss_includes_the_discriminator_term() -> None:
    torch.manual_seed(0)
    data = prepare(_goal_windows(32, seed=2))
    batch = data.batch(torch.arange(32))
    model, disc = TrajectoryModel(TINY), Discriminator(TINY_D)
    total, mse, adv, _ = generator_loss(model, disc, batch, adv_weight=0.5)
    assert float(adv.detach()) > 0
    assert float(total.detach()) == pytest.approx(float(mse.detach()) + 0.5 * float(adv.detach()), rel=1e-6)

    def grads(weight: float) -> torch.Tensor:
        model.zero_grad()
        generator_loss(model, disc, batch, weight)[0].backward()
        return torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])

    g0, g1 = grads(0.0), grads(1.0)
    assert float((g1 - g0).norm()) > 1e-3 * float(g0.norm())  # the discriminator's term moves the generator
    # and the term is the discriminator's judgement: another discriminator gives another loss
    other = Discriminator(TINY_D)
    assert float(generator_loss(model, other, batch, 0.5)[2].detach()) != pytest.approx(float(adv.detach()), rel=1e-4)
    # without a discriminator (BC) the loss is the MSE alone
    t_bc, m_bc, a_bc, _ = generator_loss(model, None, batch, 0.5)
    assert float(t_bc.detach()) == float(m_bc.detach()) and float(a_bc) == 0.0


def test_goalgail_trains_its_discriminator_and_logs_it_every_epoch(learned_demo: store.DemoSet) -> None:
    tr, va = windows_from_tracks(learned_demo.tracks("train"), 0.3, seed=0, stride=5)
    logged: list[dict[str, float]] = []
    res = train(tr, va, TrainConfig(algo="goalgail", epochs=3, batch_size=64, max_steps_per_epoch=6, seed=0,
                                    model=TINY, discriminator=TINY_D), on_epoch=logged.append)
    assert res.discriminator is not None and len(logged) == 3 and logged == res.epochs
    for m in logged:
        assert 0.0 <= m["disc_acc"] <= 1.0 and 0.0 <= m["val_disc_acc"] <= 1.0
        assert m["disc_loss"] > 0 and m["train_adv"] > 0
        weight = TrainConfig().adv_weight
        assert m["train_loss"] == pytest.approx(m["train_mse"] + weight * m["train_adv"], rel=1e-5)
    torch.manual_seed(0)  # the initial weights train() started from
    TrajectoryModel(TINY)
    init = Discriminator(TINY_D)
    assert any(not torch.equal(a, b) for a, b in zip(res.discriminator.state_dict().values(),
                                                      init.state_dict().values(), strict=True))
    # a discriminator step lowers its loss on the batch it saw
    data = prepare(tr)
    b = data.batch(torch.arange(64))
    with torch.no_grad():
        gen = res.model(b[0], b[1], b[2], b[3])
    disc = res.discriminator.train()
    before, _ = discriminator_loss(disc, b, gen)
    opt = torch.optim.SGD(disc.parameters(), lr=0.05)
    opt.zero_grad()
    before.backward()
    opt.step()
    after, _ = discriminator_loss(disc, b, gen)
    assert float(after.detach()) < float(before.detach())


# --- training and checkpoints --------------------------------------------------------------------------------


def test_windows_are_split_by_scene_file(learned_demo: store.DemoSet) -> None:
    tracks = learned_demo.tracks("train")
    tr, va = windows_from_tracks(tracks, 0.3, seed=0)
    sources_tr = {tracks[i].source for i in np.unique(tr.track)}
    train_tracks, val_tracks = split_tracks(tracks, 0.3, 0)
    sources_va = {val_tracks[i].source for i in np.unique(va.track)}
    assert len(tr) > 0 and len(va) > 0
    assert sources_va and not (sources_va & {t.source for t in train_tracks})
    assert sources_tr  # indices are into each split's own track list; check shapes too
    assert tr.history.shape[1:] == (HISTORY_SAMPLES, 3) and va.future.shape[1:] == (FUTURE_SAMPLES, 3)


def test_training_is_seeded(learned_demo: store.DemoSet) -> None:
    tr, va = windows_from_tracks(learned_demo.tracks("train"), 0.3, seed=0, stride=7)

    def run(seed: int) -> dict[str, torch.Tensor]:
        cfg = TrainConfig(algo="bc", epochs=1, batch_size=32, max_steps_per_epoch=4, seed=seed, model=TINY)
        return train(tr, va, cfg).model.state_dict()

    a, b, c = run(1), run(1), run(2)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model, disc = TrajectoryModel(TINY), Discriminator(TINY_D)
    for p in model.decoder[-1].parameters():
        torch.nn.init.normal_(p, std=0.2)
    meta = {"command": "python -m app train --algo goalgail", "seed": 3, "metrics": [{"epoch": 1.0}]}
    path = save_checkpoint(tmp_path / "g.pt", "goalgail", model, meta, disc)
    ck = load_checkpoint(path)
    assert ck.algo == "goalgail" and ck.metadata == meta and ck.model.args == TINY
    assert ck.discriminator is not None and ck.discriminator.args == TINY_D
    h = _flown(_state(), "90kt/0fpm/L45", 12)
    a = LearnedPolicy(model, "a", LIB).predict(h, "E")
    b = LearnedPolicy(ck.model, "b", LIB).predict(h, "E")
    np.testing.assert_array_equal(a, b)
    pol = load_policy(str(path), LIB)
    assert pol.name == "goalgail:g.pt" and pol.metadata["seed"] == 3


def test_bad_checkpoints_are_rejected_with_their_name(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="junk.pt"):
        load_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(DataError, match="other.pt: not a policy checkpoint"):
        load_checkpoint(other)
    wrong = tmp_path / "wrong.pt"
    save_checkpoint(wrong, "bc", TrajectoryModel(TINY))
    blob = torch.load(wrong, weights_only=True)
    blob["model_args"]["hidden"] = 64
    torch.save(blob, wrong)
    with pytest.raises(DataError, match="does not match"):
        load_checkpoint(wrong)


# --- the app -------------------------------------------------------------------------------------------------


def test_app_loads_learned_policies_by_name_and_path(tmp_path: Path) -> None:
    from app.setup import build_setup
    from app.setup import load_policy as app_load_policy

    for name in ("bc", "goalgail"):
        pol = app_load_policy(name, LIB)
        assert isinstance(pol, LearnedPolicy) and pol.name == name
        assert "python -m app train --algo " + name in pol.metadata["command"]
    path = save_checkpoint(tmp_path / "mine.pt", "bc", TrajectoryModel(TINY))
    assert app_load_policy(str(path), LIB).name == "bc:mine.pt"
    with pytest.raises(ConfigError):
        app_load_policy("dqn", LIB)
    setup = build_setup(airfield.Scenario("W", "R26"), "bc", simulations=16)
    assert isinstance(setup.policy, LearnedPolicy)


def test_train_command_writes_a_checkpoint_that_flies(learned_demo: store.DemoSet, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from app.cli import main

    data = tmp_path / "scenes" / "processed_data" / "train"
    data.mkdir(parents=True)
    for f in sorted(learned_demo.train_dir.glob("*.txt"))[:8]:
        shutil.copy(f, data / f.name)
    out = tmp_path / "bc.pt"
    code = main(["train", "--algo", "bc", "--data", str(tmp_path / "scenes"), "--out", str(out), "--epochs", "1",
                 "--seed", "4", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["out"] == str(out) and summary["epochs"] == 1 and summary["val_ade_m"] > 0
    ck = load_checkpoint(out)
    assert ck.algo == "bc" and len(ck.metadata["metrics"]) == 1 and ck.metadata["seed"] == 4
    assert ck.metadata["command"].startswith("python -m app train --algo bc --data ")
    assert "--epochs 1 --seed 4" in ck.metadata["command"]
    assert {"val_ade_m", "val_fde_m"} <= set(ck.metadata["metrics"][0])
    from app.setup import build_setup
    from planner.search import Search

    setup = build_setup(airfield.Scenario("W", "R26"), str(out), simulations=24)
    search = Search(setup.scenario, setup.policy, setup.value, setup.library, setup.rules.rules, setup.config)
    res = search.run(airfield.start_state("W")[None], seed=0)
    assert res.simulations == 24 and 0 <= res.action < LIB.n_actions


def test_evaluate_and_bench_run_with_the_learned_priors(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from app.bench import bench_history, search_rate
    from app.cli import main
    from app.setup import build_setup

    assert main(["evaluate", "--cells", "SW->R26", "--episodes", "1", "--workers", "1", "--simulations", "20",
                 "--max-steps", "2", "--policy", "goalgail", "--json"]) == 0
    cells = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["cells"]
    assert [(c["planner"], c["policy"]) for c in cells] == [("goalgail+MCTS", "goalgail"),
                                                            ("goalgail+MCTS+STL", "goalgail")]
    assert search_rate(None, bench_history(), 40, 1, "bc") > 0
    # the bench's history keeps every goal out of reach, whatever the primitives' turns: no child of its last
    # state meets an event, so the search expands a new node in every simulation
    for turns in ("runway", "relative"):
        library = build_setup(airfield.Scenario("SW", "R26"), "heuristic", turns=turns).library
        kids = library.rollout(bench_history()[-1])
        assert np.all(airfield.first_event(kids)[0] == airfield.EVENT_NONE)


def test_value_functions_by_name() -> None:
    from app.setup import load_value
    from planner.policy import ProgressValue

    assert isinstance(load_value("progress"), ProgressValue)
    with pytest.raises(ConfigError, match="unknown value function 'votes'"):
        load_value("votes")


def test_a_checkpoint_whose_network_would_be_huge_is_refused_before_it_is_built(tmp_path: Path) -> None:
    # Every size within its own bound, their product ~270 M parameters: refused from the meta-device probe,
    # without allocating the gigabyte.
    import planner.learned as learned

    path = tmp_path / "huge.pt"
    torch.save({"format": learned.CHECKPOINT_FORMAT, "algo": "bc", "metadata": {}, "state_dict": {},
                "model_args": {"channels": 1024, "levels": 8, "kernel": 16, "goal_dim": 32, "hidden": 256,
                               "goal_input": False}}, path)
    with pytest.raises(DataError, match="parameters, more than the 20,000,000 allowed"):
        learned.load_checkpoint(path)
    assert load_policy("goalgail", LIB).name  # the shipped ones load
