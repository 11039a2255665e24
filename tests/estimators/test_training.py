import math

import numpy as np
import pytest
import torch

from pourfeel.data import schema
from pourfeel.errors import ConfigError, DatasetError
from pourfeel.estimators import jit, training
from pourfeel.estimators.engines import kernel_key
from pourfeel.estimators.features import feature_names, gather_trials, synthetic_trials
from pourfeel.estimators.networks import arch_for, init_state
from pourfeel.estimators.training import (
    FastTrainer,
    NumbaTrainer,
    ReferenceTrainer,
    TrainConfig,
    fit,
    prepare,
    split_counts,
    split_trials,
    train_estimator,
)

KINDS = ["proprioceptive", "tactile", "multimodal"]


@pytest.fixture(scope="module")
def trials():
    return synthetic_trials(12, 200, seed=3)


def test_paper_defaults():
    c = TrainConfig()
    assert (c.epochs, c.batch_size, c.lr, c.lr_decay, c.lr_step_epochs) == (2000, 5000, 0.005, 0.7, 125)
    assert (c.train_trials, c.val_trials, c.test_trials) == (210, 20, 20)
    with pytest.raises(ConfigError, match="engine"):
        TrainConfig(engine="turbo")
    with pytest.raises(ConfigError, match="batch_size"):
        TrainConfig(batch_size=0)


def test_split_counts_exact_and_proportional():
    c = TrainConfig()
    assert split_counts(250, c) == (210, 20, 20)
    assert split_counts(25, c) == (21, 2, 2)
    assert split_counts(12, c) == (10, 1, 1)
    assert split_counts(3, c) == (1, 1, 1)
    assert sum(split_counts(1000, c)) == 1000
    with pytest.raises(DatasetError, match="at least 3 trials"):
        split_counts(2, c)


def test_split_is_by_trial_disjoint_and_seeded():
    ids = [f"t{i:03d}" for i in range(250)]
    c = TrainConfig()
    s = split_trials(ids, c, seed=1)
    assert (len(s.train), len(s.val), len(s.test)) == (210, 20, 20)
    assert set(s.train) | set(s.val) | set(s.test) == set(ids)
    assert not (set(s.train) & set(s.val) or set(s.train) & set(s.test) or set(s.val) & set(s.test))
    assert split_trials(ids, c, seed=1) == s
    assert split_trials(ids, c, seed=2) != s


def test_normalisation_is_fitted_on_training_trials_only(trials):
    kind = "proprioceptive"
    cfg = TrainConfig(epochs=1, batch_size=500)
    prep = prepare(kind, trials, cfg, seed=0)
    arr = gather_trials(trials, feature_names(kind))
    x_train, _ = arr.select(prep.split.train).stacked()
    x_all, _ = arr.stacked()
    np.testing.assert_allclose(prep.normalizer.mean, x_train.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(prep.normalizer.std, x_train.std(axis=0), rtol=1e-12)
    assert not np.allclose(prep.normalizer.mean, x_all.mean(axis=0), rtol=1e-6)
    assert prep.rows["train"] == x_train.shape[0]


def _trainer(engine, arch, z, y, cfg, state):
    return (FastTrainer if engine == "torch" else NumbaTrainer)(arch, z, y, cfg, state)


@pytest.mark.parametrize("engine", ["torch", "numba"])
@pytest.mark.parametrize("kind", KINDS)
def test_fast_step_equals_the_reference_loop_step_by_step(kind, engine, trials):
    cfg = TrainConfig(batch_size=300)
    prep = prepare(kind, trials, cfg, seed=0)
    z, y = (a.astype(np.float32) for a in prep.train)
    state = init_state(prep.arch, 11)
    ref = ReferenceTrainer(prep.arch, torch.from_numpy(z), torch.from_numpy(y), cfg, state)
    fast = _trainer(engine, prep.arch, z, y, cfg, state)
    for k, v in fast.state().items():  # packing the weights is exact
        assert torch.equal(v, state[k])
    perm = torch.randperm(len(y), generator=torch.Generator().manual_seed(0))
    batches = list(perm.split(300))
    for idx in batches[:4] + [batches[-1]]:  # the last one is short (2000 % 300 rows)
        ref.step(idx)
        fast.step(idx)
        a, b = ref.state(), fast.state()
        for name in a:
            # Adam moves every weight by ~lr = 5e-3 per step; the engines agree to float32 rounding
            torch.testing.assert_close(b[name], a[name], rtol=0, atol=2e-7)
    z_val, y_val = (a.astype(np.float32) for a in prep.val)
    packed = fast.pack(z_val, y_val)
    assert fast.packed_val_loss(packed) == pytest.approx(
        ref.val_loss(torch.from_numpy(z_val), torch.from_numpy(y_val)), rel=1e-5)
    sse = fast.end_epoch()
    assert sse > 0 and fast.end_epoch() == 0.0


def test_flat_adam_is_torch_adam_bit_for_bit():
    # Given the same gradients, FastTrainer's update is torch.optim.Adam's, to the last bit.
    arch = arch_for("proprioceptive")
    cfg = TrainConfig()
    z, y = np.zeros((4, 8), np.float32), np.zeros(4, np.float32)
    fast = FastTrainer(arch, z, y, cfg, init_state(arch, 0))
    p = torch.nn.Parameter(fast.P.clone())
    opt = torch.optim.Adam([p], lr=cfg.lr, betas=(cfg.beta1, cfg.beta2), eps=cfg.eps)
    g = torch.Generator().manual_seed(1)
    for _ in range(20):
        grad = torch.randn(fast.P.shape, generator=g) * 10 ** torch.randint(-6, 2, (1,), generator=g).item()
        fast.G.copy_(grad)
        fast._adam()
        p.grad = grad.clone()
        opt.step()
        assert torch.equal(fast.P, p.detach())


@pytest.mark.filterwarnings("ignore:Detected call of")  # schedule stepped without data on purpose
def test_learning_rate_follows_steplr():
    cfg = TrainConfig(lr_step_epochs=3, lr_decay=0.5)
    arch = arch_for("proprioceptive")
    z, y = np.zeros((4, 8), np.float32), np.zeros(4, np.float32)
    fast = FastTrainer(arch, z, y, cfg, init_state(arch, 0))
    ref = ReferenceTrainer(arch, torch.from_numpy(z), torch.from_numpy(y), cfg, init_state(arch, 0))
    for _ in range(10):
        assert fast.lr == ref.lr
        fast.end_epoch()
        ref.end_epoch()
    assert fast.lr == pytest.approx(0.005 * 0.5**3)


def test_fast_and_reference_runs_end_at_the_same_losses(trials):
    out = {}
    for engine in ("fast", "torch", "reference"):
        cfg = TrainConfig(epochs=6, batch_size=256, engine=engine)
        prep = prepare("multimodal", trials, cfg, seed=4)
        out[engine] = fit(prep.arch, prep.train, prep.val, cfg, seed=4)
    r = out["reference"].history
    assert out["torch"].history.engine == "torch" and r.engine == "reference"
    assert out["fast"].history.engine == "numba"
    for engine in ("fast", "torch"):
        f = out[engine].history
        np.testing.assert_allclose(f.val_loss, r.val_loss, rtol=1e-4)
        np.testing.assert_allclose(f.train_loss, r.train_loss, rtol=1e-4)
        assert f.best_epoch == r.best_epoch
        for k in out[engine].state:
            torch.testing.assert_close(out[engine].state[k], out["reference"].state[k], rtol=0, atol=1e-5)


def test_fast_needs_no_c_compiler(trials, tmp_path, monkeypatch):
    # nothing to compile C with: no compiler on the PATH, CC naming one that does not exist
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setattr(jit, "_kernels", {})
    monkeypatch.setattr(jit, "_warmup", {})
    monkeypatch.setattr(jit, "_notes", {})
    est, hist = train_estimator("proprioceptive", trials, TrainConfig(epochs=2, batch_size=500), seed=0)
    assert hist.engine == "numba" and "numba kernel" in jit.kernel_note(kernel_key(est.arch))
    ref, _ = train_estimator("proprioceptive", trials, TrainConfig(epochs=2, batch_size=500, engine="torch"), seed=0)
    for k in est.weights:
        np.testing.assert_allclose(est.weights[k], ref.weights[k], rtol=0, atol=1e-5)


@pytest.mark.parametrize("rows", [1, 5, 16, 17, 47])
def test_the_compiled_step_on_batches_that_do_not_fill_its_blocks(rows, trials):
    # the step works in blocks of jit.LN rows; a batch's last block is partly masked
    cfg = TrainConfig(batch_size=rows)
    prep = prepare("multimodal", trials, cfg, seed=0)
    z, y = (a.astype(np.float32) for a in prep.train)
    state = init_state(prep.arch, 2)
    ref = ReferenceTrainer(prep.arch, torch.from_numpy(z), torch.from_numpy(y), cfg, state)
    fast = NumbaTrainer(prep.arch, z, y, cfg, state)
    idx = torch.randperm(len(y), generator=torch.Generator().manual_seed(rows))[:rows]
    for _ in range(3):
        ref.step(idx)
        fast.step(idx)
    for name, v in ref.state().items():
        torch.testing.assert_close(fast.state()[name], v, rtol=0, atol=2e-7)
    assert fast.end_epoch() == pytest.approx(ref.end_epoch(), rel=1e-5)


def test_the_compiled_steps_warm_up_is_measured_once_per_process(trials, monkeypatch):
    monkeypatch.setattr(jit, "_kernels", {})
    monkeypatch.setattr(jit, "_warmup", {})
    monkeypatch.setattr(jit, "_notes", {})
    cfg = TrainConfig(epochs=2, batch_size=500)
    _, first = train_estimator("proprioceptive", trials, cfg, seed=0)
    _, again = train_estimator("proprioceptive", trials, cfg, seed=0)
    assert first.engine == again.engine == "numba"
    assert 0 < first.warmup_seconds <= first.seconds  # compiled, or loaded from the cache, in this run
    assert again.warmup_seconds == 0.0  # the same process reuses it
    assert first.to_json()["warmup_seconds"] == first.warmup_seconds
    _, torch_run = train_estimator("proprioceptive", trials, TrainConfig(epochs=2, batch_size=500, engine="torch"), seed=0)
    assert torch_run.engine == "torch" and torch_run.warmup_seconds == 0.0


def test_data_beyond_the_compiled_steps_32_bit_offsets_trains_on_the_torch_engine(trials, monkeypatch):
    from pourfeel.estimators import engines

    arch = arch_for("proprioceptive")
    z, y = np.zeros((100, 8), np.float32), np.zeros(100, np.float32)
    monkeypatch.setattr(engines, "KERNEL_MAX_FLOATS", 99 * 16)  # pretend 100 rows overflow the offsets
    monkeypatch.setattr(training, "KERNEL_MAX_FLOATS", 99 * 16)
    with pytest.raises(ValueError, match="too many for the compiled step"):
        NumbaTrainer(arch, z, y, TrainConfig(), init_state(arch, 0))
    cfg = TrainConfig(epochs=2, batch_size=500)
    prep = prepare("proprioceptive", trials, cfg, seed=0)
    assert prep.train[0].shape[0] * 16 > 99 * 16
    assert fit(prep.arch, prep.train, prep.val, cfg, seed=0).history.engine == "torch"


@pytest.mark.parametrize("kind", KINDS)
def test_training_learns_and_keeps_the_best_epoch(kind, trials):
    seen = []
    cfg = TrainConfig(epochs=40, batch_size=256, val_every=3)
    est, hist = train_estimator(kind, trials, cfg, seed=0, progress=seen.append, dataset_fingerprint="abc")
    assert [p.epoch for p in seen] == list(range(1, 41))
    assert hist.val_epochs == [*range(3, 40, 3), 40]
    assert hist.train_loss[-1] < 0.1 * hist.train_loss[0]
    assert hist.best_val_loss == min(hist.val_loss)
    assert hist.best_epoch == hist.val_epochs[int(np.argmin(hist.val_loss))]
    # the returned weights are the best epoch's: their validation MSE is the recorded one
    arr = gather_trials(trials, est.features).select(est.info["split"]["val"])
    x, y = arr.stacked()
    assert np.mean((est.predict(x) - y) ** 2) == pytest.approx(hist.best_val_loss, rel=1e-4)
    info = est.info
    assert info["dataset_fingerprint"] == "abc" and info["seed"] == 0
    assert info["best_epoch"] == hist.best_epoch
    assert sorted(info["split"]["train"] + info["split"]["val"] + info["split"]["test"]) == list(range(12))
    assert math.isfinite(info["val_loss_n2"])


def test_same_seed_same_weights_different_seed_different(trials):
    cfg = TrainConfig(epochs=3, batch_size=256)
    a, _ = train_estimator("tactile", trials, cfg, seed=5)
    b, _ = train_estimator("tactile", trials, cfg, seed=5)
    c, _ = train_estimator("tactile", trials, cfg, seed=6)
    assert all(np.array_equal(a.weights[k], b.weights[k]) for k in a.weights)
    assert not np.array_equal(a.weights["hidden.weight"], c.weights["hidden.weight"])


def test_target_scaling_is_recorded_and_predictions_stay_in_newtons(trials):
    cfg = TrainConfig(epochs=30, batch_size=256, normalize_target=True)
    est, hist = train_estimator("proprioceptive", trials, cfg, seed=0)
    y_train = gather_trials(trials, est.features).select(est.info["split"]["train"]).stacked()[1]
    assert est.target_mean == pytest.approx(y_train.mean()) and est.target_std == pytest.approx(y_train.std())
    arr = gather_trials(trials, est.features).select(est.info["split"]["val"])
    x, y = arr.stacked()
    assert np.mean((est.predict(x) - y) ** 2) == pytest.approx(hist.best_val_loss, rel=1e-4)


def test_a_short_last_batch_and_a_batch_larger_than_the_data(trials):
    for bs in (7000, 333):
        cfg = TrainConfig(epochs=2, batch_size=bs)
        est, hist = train_estimator("proprioceptive", trials, cfg, seed=0)
        assert hist.steps == 2 * math.ceil(hist.rows["train"] / bs)
        assert np.isfinite(est.predict(np.zeros((1, 8)))).all()


def test_bad_inputs_are_reported(trials):
    with pytest.raises(ConfigError, match="unknown estimator kind"):
        train_estimator("sonar", trials, TrainConfig(epochs=1))
    broken = [{k: v for k, v in t.items() if k != schema.TARGET} for t in trials]
    with pytest.raises(DatasetError, match="gt_poured_n"):
        train_estimator("proprioceptive", broken, TrainConfig(epochs=1))
