"""propvent.chain.classifier: the compiled and ONNX paths must reproduce XGBoost's own probabilities (no timings here).

Kinds of equality (issue 17): compiled C trees against XGBoost are two implementations: probabilities
within classifier.VERIFY_ATOL, the same check the monitor makes at load time on every machine."""
import logging

import numpy as np
import pytest
import xgboost as xgb

from propvent.chain import classifier as clf_mod
from propvent.chain.classifier import Classifier, ConversionError

N_FEATURES, N_CLASSES = 4, 4
ATOL = 1e-5
HAS_ONNX = clf_mod.onnx_available()
needs_onnx = pytest.mark.skipif(not HAS_ONNX, reason="the optional [onnx] extra is not installed")
FAST = ["compiled", pytest.param("onnx", marks=needs_onnx)]


def _dataset(n, seed):
    """Synthetic 4-class problem; feature 3 is quantised so test rows sit exactly on split thresholds."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, N_FEATURES)).astype(np.float32)
    X[:, 3] = np.round(X[:, 3] * 4) / 4
    score = X[:, 0] + 0.6 * X[:, 1] * X[:, 2] + 0.4 * X[:, 3] + 0.3 * rng.normal(size=n)
    y = np.digitize(score, [-1.0, 0.0, 1.0])            # 0..3 = states 1..4
    return X, y


def _train(rounds=120, max_depth=5, feature_names=None, **extra):
    X, y = _dataset(3000, seed=0)
    params = {"objective": "multi:softprob", "num_class": N_CLASSES, "max_depth": max_depth,
              "eta": 0.2, "nthread": 1, "seed": 0, **extra}
    return xgb.train(params, xgb.DMatrix(X, y, feature_names=feature_names), rounds)


@pytest.fixture(scope="module")
def booster():
    return _train()


@pytest.fixture(scope="module", params=FAST)
def fast_clf(booster, request, tmp_path_factory):
    """Each exact fast path; the compiled one builds into a fresh cache directory."""
    mp = pytest.MonkeyPatch()
    mp.setattr(clf_mod, "CACHE_DIR", tmp_path_factory.mktemp("cache"))
    clf = Classifier(booster, backend=request.param)
    mp.undo()
    assert clf.backend == request.param
    return clf


@pytest.fixture(scope="module")
def rows():
    X, _ = _dataset(1000, seed=1)
    X[::7] *= 3.0                                        # some rows outside the training range
    train_X, _ = _dataset(3000, seed=0)
    X[1::5] = train_X[:200]                              # rows the cut points were taken from
    return X


def test_batch_matches_xgboost(booster, fast_clf, rows):
    ref = booster.inplace_predict(rows)
    got = fast_clf.predict_proba(rows)
    assert got.shape == (len(rows), N_CLASSES)
    np.testing.assert_allclose(got, ref, rtol=0, atol=ATOL)
    np.testing.assert_allclose(got.sum(axis=1), 1.0, atol=1e-5)


def test_single_row_matches_xgboost(booster, fast_clf, rows):
    ref = booster.inplace_predict(rows)
    got = np.stack([fast_clf.predict_proba(r) for r in rows])
    assert got.shape == (len(rows), N_CLASSES)
    np.testing.assert_allclose(got, ref, rtol=0, atol=ATOL)
    # float64 rows go through the same float32 cast XGBoost applies internally
    got64 = np.stack([fast_clf.predict_proba(r.astype(np.float64)) for r in rows[:100]])
    np.testing.assert_allclose(got64, ref[:100], rtol=0, atol=ATOL)
    one = fast_clf.predict_proba(list(map(float, rows[0])))    # plain list works too
    np.testing.assert_allclose(one, ref[0], rtol=0, atol=ATOL)
    # the monitor's per-sample path: a list of Python floats, same numbers
    got1 = [fast_clf.predict_proba_one(r.tolist()) for r in rows]
    assert type(got1[0]) is list and type(got1[0][0]) is float
    np.testing.assert_allclose(np.array(got1), ref, rtol=0, atol=ATOL)


def test_missing_values_follow_default_direction(booster, fast_clf, rows):
    X = rows.copy()
    X[np.random.default_rng(2).random(X.shape) < 0.2] = np.nan
    ref = booster.inplace_predict(X)
    np.testing.assert_allclose(fast_clf.predict_proba(X), ref, rtol=0, atol=ATOL)
    np.testing.assert_allclose(fast_clf.predict_proba(X[3]), ref[3], rtol=0, atol=ATOL)
    np.testing.assert_allclose(fast_clf.predict_proba_one(X[3].tolist()), ref[3], rtol=0, atol=ATOL)
    np.testing.assert_allclose(fast_clf.predict_proba_one(rows[3].tolist()), booster.inplace_predict(rows[3:4])[0],
                               rtol=0, atol=ATOL)   # a missing value does not stick to the next row


def test_single_row_result_is_not_a_reused_buffer(fast_clf, rows):
    p0 = fast_clf.predict_proba(rows[0])
    keep = p0.copy()
    fast_clf.predict_proba(rows[1])
    np.testing.assert_array_equal(p0, keep)


def test_load_time_check_ran(fast_clf):
    assert fast_clf.max_verify_error is not None and fast_clf.max_verify_error <= ATOL
    assert fast_clf.fallback_reason is None


def test_predict_state(booster, fast_clf, rows):
    ref = booster.inplace_predict(rows)
    states = fast_clf.predict_state(rows)
    assert states.shape == (len(rows),)
    assert set(np.unique(states)) <= {1, 2, 3, 4}
    assert len(np.unique(states)) >= 3                   # the model really discriminates
    # identical except where two classes tie to within float rounding
    top2 = np.sort(ref, axis=1)[:, -2:]
    clear = (top2[:, 1] - top2[:, 0]) > 1e-4
    np.testing.assert_array_equal(states[clear], ref.argmax(axis=1)[clear] + 1)
    s = fast_clf.predict_state(rows[0])
    assert isinstance(s, int) and 1 <= s <= 4


def test_round_trip_ubj_file(booster, tmp_path, rows, monkeypatch):
    path = tmp_path / "vent.ubj"
    booster.save_model(path)
    monkeypatch.setattr(clf_mod, "CACHE_DIR", tmp_path / "cache")
    for backend in ("auto", "compiled", "onnx", "xgboost") if HAS_ONNX else ("auto", "compiled", "xgboost"):
        clf = Classifier(path, backend=backend)
        assert clf.backend == ("compiled" if backend == "auto" else backend)
        np.testing.assert_allclose(clf.predict_proba(rows), booster.inplace_predict(rows),
                                   rtol=0, atol=ATOL)
    assert Classifier(str(path), backend="xgboost").source == str(path)
    assert len(list((tmp_path / "cache").glob("*.so"))) == 1          # compiled once, then cached


def test_compiled_needs_a_c_compiler(booster, tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(clf_mod, "CACHE_DIR", tmp_path)
    monkeypatch.setattr(clf_mod, "C_COMPILER", "no-such-cc")
    with pytest.raises(ConversionError, match="no C compiler"):
        Classifier(booster, backend="compiled")
    with caplog.at_level(logging.WARNING, logger="propvent.chain.classifier"):
        clf = Classifier(booster, backend="auto")
    assert clf.backend == ("onnx" if HAS_ONNX else "xgboost") and "no C compiler" in clf.fallback_reason


def test_bare_name_resolves_in_models_dir(booster, tmp_path, monkeypatch, rows):
    booster.save_model(tmp_path / "vent_a.ubj")
    monkeypatch.setenv("PROPVENT_MODELS", str(tmp_path))
    clf = Classifier("vent_a", backend="xgboost")
    assert clf.source == str(tmp_path / "vent_a.ubj")
    np.testing.assert_array_equal(clf.predict_proba(rows[:5]), booster.inplace_predict(rows[:5]))
    with pytest.raises(FileNotFoundError, match="vent_b"):
        Classifier("vent_b")


def test_xgboost_backend(booster, rows):
    clf = Classifier(booster, backend="xgboost")
    assert clf.backend == "xgboost"
    ref = booster.inplace_predict(rows[:50])
    np.testing.assert_array_equal(clf.predict_proba(rows[:50]), ref)
    np.testing.assert_array_equal(np.stack([clf.predict_proba(r) for r in rows[:50]]), ref)
    assert clf.predict_state(rows[0]) == int(ref[0].argmax()) + 1


def test_auto_falls_back_with_warning(booster, rows, monkeypatch, caplog):
    def broken(*args, **kwargs):
        raise RuntimeError("converter exploded")
    monkeypatch.setattr(clf_mod, "booster_to_onnx", broken)
    monkeypatch.setattr(clf_mod, "compiled_library", broken)
    with caplog.at_level(logging.WARNING, logger="propvent.chain.classifier"):
        clf = Classifier(booster, backend="auto")
    assert clf.backend == "xgboost"
    assert "converter exploded" in clf.fallback_reason
    assert any("using the xgboost backend" in r.message for r in caplog.records)
    np.testing.assert_allclose(clf.predict_proba_one(rows[0].tolist()), booster.inplace_predict(rows[:1])[0], atol=0)
    np.testing.assert_array_equal(clf.predict_proba(rows[:5]), booster.inplace_predict(rows[:5]))
    with pytest.raises(ConversionError):
        Classifier(booster, backend="onnx")


@needs_onnx
def test_inexact_conversion_is_rejected(booster, monkeypatch):
    """A converter that silently changes the model (e.g. drops per-class intercepts) must not be used."""
    real = clf_mod.booster_to_onnx

    def shifted(b, n_features):
        model = real(b, n_features)
        for node in model.graph.node:
            for a in node.attribute:
                if a.name == "base_values":
                    a.floats[:] = [a.floats[0]] * len(a.floats)
        return model
    monkeypatch.setattr(clf_mod, "booster_to_onnx", shifted)
    with pytest.raises(ConversionError, match="disagrees"):
        Classifier(booster, backend="onnx")
    monkeypatch.setattr(clf_mod, "C_COMPILER", "no-such-cc")
    assert Classifier(booster, backend="auto").backend == "xgboost"


@pytest.mark.parametrize("backend", FAST)
def test_feature_names_do_not_block_conversion(rows, backend, tmp_path, monkeypatch):
    monkeypatch.setattr(clf_mod, "CACHE_DIR", tmp_path)
    b = _train(rounds=20, max_depth=3, feature_names=["omega", "current", "q", "h"])
    clf = Classifier(b, backend=backend)
    np.testing.assert_allclose(clf.predict_proba(rows), b.inplace_predict(rows), rtol=0, atol=ATOL)
    assert b.feature_names == ["omega", "current", "q", "h"]       # caller's Booster untouched


def test_bad_inputs(fast_clf, booster):
    with pytest.raises(ValueError):
        fast_clf.predict_proba(np.zeros(3))
    with pytest.raises(ValueError):
        fast_clf.predict_proba(np.zeros(1))                # would broadcast silently otherwise
    with pytest.raises(ValueError):
        fast_clf.predict_proba(np.zeros((2, 5)))
    with pytest.raises(ValueError):
        fast_clf.predict_proba(np.zeros((1, 2, 4)))
    assert fast_clf.predict_proba(np.zeros((0, 4))).shape == (0, N_CLASSES)
    with pytest.raises(ValueError, match="4 features"):
        fast_clf.predict_proba_one([0.0, 1.0, 2.0])
    with pytest.raises(ValueError):
        Classifier(booster, backend="tl2cgen")


def test_rejects_non_softprob_model():
    X, y = _dataset(300, seed=3)
    b = xgb.train({"objective": "multi:softmax", "num_class": N_CLASSES, "nthread": 1},
                  xgb.DMatrix(X, y), 5)
    with pytest.raises(ValueError, match="multi:softprob"):
        Classifier(b)


def test_bench_monitor_path_runs(small_model):
    """The per-stage timing tool runs the monitor's real path with both exact backends (no timing asserts)."""
    from propvent.bench_classifier import monitor_path
    for backend in ("compiled", "onnx") if HAS_ONNX else ("compiled",):
        r = monitor_path(str(small_model), backend, 0.0, n=200, warmup=50)
        assert set(r) == {"decode", "features", "classifier", "strategy", "publish", "logging", "total"}
        assert r["total"] > 0


def test_block_is_one_call_equal_to_rows_and_to_xgboost(booster, fast_clf, rows):
    """(N, F) -> (N, 4) in one call: the same numbers as row by row (bit for bit on the compiled path,
    where both run the same C), within ATOL of XGBoost, for any block size and memory layout."""
    X = np.tile(rows, (3, 1))
    X[np.random.default_rng(5).random(X.shape) < 0.1] = np.nan
    ref = booster.inplace_predict(X)
    got = fast_clf.predict_proba(X)
    np.testing.assert_allclose(got, ref, rtol=0, atol=ATOL)
    one = np.array([fast_clf.predict_proba_one(r.tolist()) for r in X[:300]], np.float32)
    if fast_clf.backend == "compiled":
        np.testing.assert_array_equal(got[:300], one)
    for n in (1, 2, 10, 400):
        np.testing.assert_array_equal(fast_clf.predict_proba(X[:n]), got[:n])
    np.testing.assert_array_equal(fast_clf.predict_proba(np.asfortranarray(X[:50].astype(np.float64))), got[:50])
    np.testing.assert_array_equal(fast_clf.predict_proba(X[::2][:50]), got[::2][:50])
    assert fast_clf.predict_proba(X[:10]).dtype == np.float32


def test_compiled_library_has_the_block_entry(booster, tmp_path, monkeypatch):
    monkeypatch.setattr(clf_mod, "CACHE_DIR", tmp_path)
    path = clf_mod.compiled_library(booster)
    assert path.name.endswith(f"-b{clf_mod.BATCH_ABI}.so")
    import ctypes
    assert hasattr(ctypes.CDLL(str(path)), "predict_batch")


def test_auto_without_the_onnx_extra(booster, rows, tmp_path, monkeypatch, caplog):
    """No ONNX packages and no C compiler: auto says so in one log line and uses XGBoost itself."""
    monkeypatch.setattr(clf_mod, "CACHE_DIR", tmp_path)
    monkeypatch.setattr(clf_mod, "C_COMPILER", "no-such-cc")
    monkeypatch.setattr(clf_mod, "onnx_available", lambda: False)
    with caplog.at_level(logging.WARNING, logger="propvent.chain.classifier"):
        clf = Classifier(booster, backend="auto")
    assert clf.backend == "xgboost"
    assert "no C compiler" in clf.fallback_reason and "pip install -e '.[onnx]'" in clf.fallback_reason
    msgs = [r.getMessage() for r in caplog.records]
    assert any("no C compiler" in m and "[onnx]" in m and "using the xgboost backend" in m for m in msgs)
    np.testing.assert_array_equal(clf.predict_proba(rows[:20]), booster.inplace_predict(rows[:20]))
    with pytest.raises(ConversionError, match=r"\[onnx\]"):
        Classifier(booster, backend="onnx")


def test_bench_block_path_runs(small_model):
    """The block-path timing tool runs the monitor's own objects per stage (no timing asserts)."""
    from propvent.bench_classifier import blocks, rows_vs_block
    for K, n, per in ((1, 1, True), (3, 10, False)):
        r = blocks(str(small_model), K, n, 0.0, samples=60, per_sample=per)
        assert set(r) == {"features", "classifier", "strategy", "total", "cpu"} and r["total"] > 0 and r["cpu"] > 0
    rows = rows_vs_block(str(small_model), 0.0, blocks=(1, 10), rows_total=50)
    assert [name for name, *_ in rows][0].startswith("predict_proba_one") and len(rows) == 3


def test_a_strategy_holding_a_compiled_classifier_can_be_copied(small_model):
    """The monitor copies its fresh strategy at every stream start: the horizon strategy holds the
    classifier, whose compiled trees are a ctypes library (once a crash of `--strategy horizon`)."""
    import copy
    from propvent.chain.strategy import HorizonStrategy
    clf = Classifier(str(small_model))
    h = copy.deepcopy(HorizonStrategy(clf, 0.5, 0.05, 3.0))
    assert h.clf is clf
