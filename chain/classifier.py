"""Ventilation-state classifier for the real-time monitor: one row per call, or a block in one call.

The model is an XGBoost Booster (objective ``multi:softprob``, classes = ventilation states
1..K encoded 0..K-1, K = 4 in propvent) saved as ``models/<name>.ubj``. The monitor calls
:meth:`Classifier.predict_proba_one` once per sample (batch-1 path) or :meth:`Classifier.predict_proba`
once per block of samples, an (N, n_features) matrix -> (N, n_classes). XGBoost's own
``inplace_predict`` has ~90 us of fixed per-call set-up plus ~0.4 us per tree (~150 us at 50 rounds
x 4 classes, 350-550 us at 200 x 4 here). Two exact faster paths:

- "compiled": the trees turned into C by tl2cgen (Treelite), compiled with the system C compiler
  once per model and cached (``$PROPVENT_CACHE`` or ``~/.cache/propvent``), with a small C loop
  ``predict_batch(X, n, out)`` compiled into the same library (float32 rows; NaN -> the missing
  marker, so it follows the learned default direction): one ctypes call per row or per block, with
  pre-bound buffers and no numpy on the single-row way.
- "onnx" (optional extra ``pip install -e '.[onnx]'``, ~170 MB): the trees converted to ONNX
  (onnxmltools), run by onnxruntime on one thread through a pre-bound I/O binding.

Measured for the shipped model's shape (67 rounds x 4 classes, depth 4) on this 2-vCPU VM
(``python -m propvent.bench_classifier --rows-vs-block [--gap-ms 1]``): compiled, one row per call
~2 us back to back; a block costs ~1 us per row (the trees themselves) from 10 rows up. Through
onnx a single row costs ~11 us back to back; both ~27 us with 1 ms sleeps between calls.
"auto" takes compiled, else onnx if its packages are installed, else XGBoost, and logs which it
uses and why (``fallback_reason``). tl2cgen 1.0 bundles Treelite 4.1 and prints a "newer Treelite
version" notice when it compiles a model read by Treelite 4.8 (needed for XGBoost 3's per-class
base_score); the load-time check below covers it.

Exactness. XGBoost stores split thresholds and leaf values as float32 and compares float32
features (``x < threshold`` goes left, NaN follows the learned default direction); the ONNX
``TreeEnsembleClassifier`` does the same (BRANCH_LT, float32 inputs, missing_value_tracks_true)
and so does tl2cgen's C (``fvalue < (float)threshold``, a missing flag per feature), so paths are
identical and probabilities differ only by float rounding in the sums and the softmax (~1e-6
measured). Inputs are cast to float32 on the way in (XGBoost does the same cast internally, so
float64 callers see the same answers from every backend). Every fast path is checked against
``inplace_predict`` at load time on probe rows placed exactly on, just below and between the
model's split thresholds (plus NaNs); a disagreement above ``VERIFY_ATOL`` makes that backend
raise and ``backend="auto"`` try the next one with a warning.

Converter pitfalls handled here (onnxmltools 1.16, XGBoost 3.x):
- XGBoost >= 3.1 saves ``base_score`` as a vector string, one intercept per class
  (``'[-3.5E-1,3.1E-1,...]'``). onnxmltools < 1.16 either failed on it or (in some releases) kept
  only the first element, silently shifting every class margin; 1.16 handles it. The load-time
  check catches a regression.
- Boosters with feature names that are not ``f0, f1, ...`` fail to convert ("Unable to interpret
  'w'"); the conversion runs on a copy with the names cleared (the ONNX input is positional).
- ``booster="dart"`` models fail to convert (KeyError 'gbtree_model_param'); "auto" falls back.
- All trees are used, as in ``Booster.inplace_predict``: an early-stopped model must be sliced
  (``booster[: booster.best_iteration + 1]``) before it is saved if only the best rounds are
  wanted.

An instance is not thread-safe: the single-row path reuses one input and one output buffer.
"""
from __future__ import annotations

import ctypes
import hashlib
import json
import logging
import os
import shutil
from pathlib import Path

import numpy as np
import xgboost as xgb

from .model_file import read_booster
from ..core import config

log = logging.getLogger(__name__)

BACKENDS = ("auto", "compiled", "onnx", "xgboost")
CACHE_DIR = Path(os.environ.get("PROPVENT_CACHE", Path.home() / ".cache" / "propvent")) / "classifiers"
C_COMPILER = "gcc"
VERIFY_ATOL = 1e-5          # max |p_fast - p_xgboost| accepted at load time
_N_PROBE = 512              # probe rows for the load-time check


def onnx_available() -> bool:
    """The optional ONNX path's packages (extra [onnx]) are installed."""
    import importlib.util
    try:
        return all(importlib.util.find_spec(m) is not None for m in ("onnxruntime", "onnxmltools", "onnx"))
    except (ImportError, ValueError):        # a broken or half-removed install counts as absent
        return False


class ConversionError(RuntimeError):
    """The Booster could not be converted to an ONNX model that reproduces it exactly."""


def _load_booster(booster_or_path) -> tuple[xgb.Booster, str]:
    if isinstance(booster_or_path, xgb.Booster):
        return booster_or_path, "<Booster>"
    path = config.model_path(booster_or_path)
    if not path.is_file():
        raise FileNotFoundError(f"model file {path} not found (train one with `propvent train` or pass a path "
                                f"to a .ubj file)")
    return read_booster(path), str(path)


def _model_info(booster: xgb.Booster) -> tuple[int, int]:
    """(n_features, n_classes); raises ValueError unless the objective is multi:softprob."""
    cfg = json.loads(booster.save_config())
    learner = cfg["learner"]
    objective = learner["objective"]["name"]
    if objective != "multi:softprob":
        raise ValueError(f"Classifier needs a multi:softprob model, got objective {objective!r}")
    n_classes = int(learner["learner_model_param"]["num_class"])
    n_features = int(booster.num_features())
    if n_classes < 2 or n_features < 1:
        raise ValueError(f"unexpected model shape: num_class={n_classes}, num_feature={n_features}")
    return n_features, n_classes


def booster_to_onnx(booster: xgb.Booster, n_features: int):
    """Convert with onnxmltools (float32 input 'input' of shape [None, n_features])."""
    import onnxmltools
    from onnxmltools.convert.common.data_types import FloatTensorType

    if booster.feature_names is not None:
        # onnxmltools only understands the default f0, f1, ... names; the input is positional.
        booster = booster.copy()
        booster.feature_names = None
        booster.feature_types = None
    return onnxmltools.convert_xgboost(
        booster, initial_types=[("input", FloatTensorType([None, n_features]))])


def _thresholds(booster: xgb.Booster, n_features: int) -> list[list[float]]:
    """Split thresholds per feature, read from the model itself (backend-independent)."""
    trees = json.loads(bytes(booster.save_raw("json")))["learner"]["gradient_booster"]["model"]["trees"]
    out: list[list[float]] = [[] for _ in range(n_features)]
    for t in trees:
        for fid, val, left in zip(t["split_indices"], t["split_conditions"], t["left_children"]):
            if left != -1:
                out[fid].append(val)
    return out


def _probe_rows(thresholds: list[list[float]], n_features: int, n: int = _N_PROBE, seed: int = 0) -> np.ndarray:
    """float32 rows with features on, just below and between the model's split thresholds."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, n_features)).astype(np.float32)
    for j, thr in enumerate(thresholds):
        if not thr:
            continue
        t = np.asarray(thr, np.float32)
        pick = t[rng.integers(0, t.size, n)]
        below = np.nextafter(pick, np.float32(-np.inf))
        between = rng.uniform(t.min() - 1.0, t.max() + 1.0, n).astype(np.float32)
        kind = rng.integers(0, 3, n)
        X[:, j] = np.where(kind == 0, pick, np.where(kind == 1, below, between))
    X[rng.random(X.shape) < 0.05] = np.nan
    return X


# One call for a whole block: tl2cgen's generated `predict` takes one row of `union Entry`; this loop,
# compiled into the same library, converts each float32 row (NaN -> the missing marker, so it follows
# the learned default direction as in XGBoost) and calls it. Bump BATCH_ABI when this source changes:
# the cache key includes it.
BATCH_ABI = 1
_BATCH_C = r"""
#include "header.h"
#if N_TARGET != 1
#error "propvent's predict_batch handles single-target models only"
#endif

/* n rows of n_feature float32 (row-major) -> n rows of MAX_N_CLASS probabilities (softmax applied). */
void predict_batch(const float *X, int n, float *out) {
  const int nf = get_num_feature();
  union Entry row[nf];
  for (int i = 0; i < n; ++i) {
    const float *x = X + (size_t)i * nf;
    float *p = out + (size_t)i * MAX_N_CLASS;
    for (int j = 0; j < nf; ++j) {
      if (isnan(x[j])) row[j].missing = -1; else row[j].fvalue = x[j];
    }
    for (int k = 0; k < MAX_N_CLASS; ++k) p[k] = 0.0f;   /* predict() accumulates into its output */
    predict(row, 0, p);                                  /* 0: apply the softmax */
  }
}
"""


def compiled_library(booster: xgb.Booster) -> Path:
    """The model's trees as a C shared library (tl2cgen) with `predict_batch` added, built once and
    cached by model content. The cache (``$PROPVENT_CACHE``, default ``~/.cache/propvent``) holds code
    this process runs: keep it private to the user."""
    import tempfile

    import tl2cgen
    import treelite

    raw = bytes(booster.save_raw("ubj"))
    path = CACHE_DIR / f"{hashlib.sha256(raw).hexdigest()[:24]}-tl2cgen{tl2cgen.__version__}-b{BATCH_ABI}.so"
    if path.is_file():
        return path
    if shutil.which(C_COMPILER) is None:
        raise ConversionError(f"no C compiler ({C_COMPILER}) on PATH to compile the trees; install gcc "
                              f"(Debian: apt install gcc) or use another backend")
    path.parent.mkdir(parents=True, exist_ok=True)
    log.info("compiling the classifier's %d boosting rounds to C (first use of this model; cached in %s)",
             booster.num_boosted_rounds(), path)
    model = treelite.frontend.from_xgboost_ubjson(raw)
    with tempfile.TemporaryDirectory() as d:
        src = Path(d)
        tl2cgen.generate_c_code(model, src, {"parallel_comp": os.cpu_count() or 1}, verbose=False)
        (src / "batch.c").write_text(_BATCH_C)
        recipe = json.loads((src / "recipe.json").read_text())
        recipe["sources"].append({"name": "batch", "length": _BATCH_C.count("\n")})
        (src / "recipe.json").write_text(json.dumps(recipe))
        built = tl2cgen.create_shared(C_COMPILER, src, verbose=False, long_build_time_warning=False)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.so")
        shutil.move(built, tmp)
    os.replace(tmp, path)   # atomic: processes compiling the same model side by side both succeed
    return path


# One backend interface: every runner has `one_list(x)` (a row -> n_classes Python floats: the monitor's
# per-sample call), `one(x)` (a row -> (n_classes,) float32) and `batch(X)` ((k, n_features) ->
# (k, n_classes) float32); `Classifier` calls only these.

class _XGBoostRunner:
    """XGBoost's own ``inplace_predict`` on the classifier's one-thread copy of the Booster."""

    def __init__(self, booster: xgb.Booster):
        self._booster = booster

    def one_list(self, x) -> list[float]:
        return self._booster.inplace_predict(np.asarray(x, np.float32).reshape(1, -1))[0].tolist()

    def one(self, x: np.ndarray) -> np.ndarray:
        return self._booster.inplace_predict(x.reshape(1, -1))[0]

    def batch(self, X: np.ndarray) -> np.ndarray:
        return self._booster.inplace_predict(X)


class _CompiledRunner:
    """The compiled trees through ctypes: ``predict_batch(const float *X, int n, float *out)``.

    `one_list` (the monitor's per-sample call) writes the row into a pre-bound ctypes buffer and
    reads Python floats back, no numpy on the way; `batch` passes a float32 matrix in one call."""

    def __init__(self, booster: xgb.Booster, n_features: int, n_classes: int):
        self.path = compiled_library(booster)
        try:
            lib = ctypes.CDLL(str(self.path))
            lib.predict_batch
        except (OSError, AttributeError):     # a damaged cache entry: build it again, once
            self.path.unlink(missing_ok=True)
            self.path = compiled_library(booster)
            lib = ctypes.CDLL(str(self.path))
        nc = ctypes.c_int32()
        lib.get_num_class(ctypes.byref(nc))
        if lib.get_num_feature() != n_features or nc.value != n_classes:
            raise ConversionError(f"{self.path}: compiled for {lib.get_num_feature()} features and {nc.value} classes, "
                                  f"the model has {n_features} and {n_classes}")
        self._lib = lib                          # keeps the library loaded
        self.n_features, self.n_classes = n_features, n_classes
        self._x = (ctypes.c_float * n_features)()
        self._p = (ctypes.c_float * n_classes)()
        self._predict_batch = lib.predict_batch
        self._predict_batch.restype = None
        self._predict_batch.argtypes = (ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p)
        self._xa, self._pa = ctypes.addressof(self._x), ctypes.addressof(self._p)

    def one_list(self, x) -> list[float]:
        self._x[:] = x                       # float32 cast
        self._predict_batch(self._xa, 1, self._pa)
        return self._p[:]

    def one(self, x) -> np.ndarray:
        return np.array(self.one_list(x), np.float32)

    def batch(self, X: np.ndarray) -> np.ndarray:
        X = np.ascontiguousarray(X, dtype=np.float32)   # the same float32 cast XGBoost applies
        n = X.shape[0]
        out = np.empty((n, self.n_classes), np.float32)
        if n:
            self._predict_batch(X.ctypes.data, n, out.ctypes.data)
        return out


class _OnnxRunner:
    """onnxruntime session, one thread, with a pre-bound single-row I/O binding."""

    def __init__(self, onnx_model, n_features: int, n_classes: int):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(onnx_model.SerializeToString(), so,
                                            providers=["CPUExecutionProvider"])
        self.input_name = self.session.get_inputs()[0].name
        # The converter emits (label int64 [N], probabilities float [N, K]); no ZipMap.
        probs = [o for o in self.session.get_outputs()
                 if o.type == "tensor(float)" and len(o.shape) == 2]
        if len(probs) != 1 or probs[0].shape[1] not in (n_classes, None):
            raise ConversionError("no [N, n_classes] float probability output in the ONNX model: "
                                  + str([(o.name, o.type, o.shape) for o in self.session.get_outputs()]))
        self.prob_name = probs[0].name
        self.n_features = n_features
        self.n_classes = n_classes

        # Single-row path: input and output live in our own buffers; a call is
        # "copy the row in, run, copy the row out" with no per-call allocation or dict building.
        # (Measured per call at 50 x 4 trees: sess.run ~15 us, run_with_ort_values ~64 us,
        # io_binding ~9-12 us.)
        self._in = np.zeros((1, n_features), np.float32)
        self._out = np.zeros((1, n_classes), np.float32)
        self._in_value = ort.OrtValue.ortvalue_from_numpy(self._in)   # shares self._in's memory
        self._binding = self.session.io_binding()
        self._binding.bind_ortvalue_input(self.input_name, self._in_value)
        self._binding.bind_output(self.prob_name, "cpu", 0, np.float32, [1, n_classes],
                                  self._out.ctypes.data)
        self._run_bound = self.session.run_with_iobinding

    def one(self, x: np.ndarray) -> np.ndarray:
        self._in[0] = x                      # casts to float32 in place
        self._run_bound(self._binding)
        return self._out[0].copy()           # the buffer is reused by the next call

    def one_list(self, x) -> list[float]:
        return self.one(x).tolist()

    def batch(self, X: np.ndarray) -> np.ndarray:
        X = np.ascontiguousarray(X, dtype=np.float32)
        return self.session.run([self.prob_name], {self.input_name: X})[0]


class Classifier:
    """Loads models/<name>.ubj; predict_proba(x) for one row (n_features,) or a batch (k, n_features) ->
    (n_classes,) / (k, n_classes) probabilities; predict_proba_one(x) -> list of n_classes floats is
    the monitor's per-sample path.

    booster_or_path: an ``xgboost.Booster``, a path to a saved model, or a bare name resolved by
    ``propvent.core.config.model_path`` (``$PROPVENT_MODELS/<name>.ubj``, else the packaged models/).
    backend: "compiled" or "onnx" (raise ConversionError if that exact fast path cannot be built),
    "xgboost" (``Booster.inplace_predict``, one thread), or "auto" (compiled, else onnx, else xgboost,
    with a warning). After construction ``backend`` is the backend actually in use and
    ``fallback_reason`` says why "auto" fell back (None otherwise). Probabilities are float32.
    """

    def __deepcopy__(self, memo):
        """A classifier is read-only after loading: copies of a strategy (a stream reset) share it, and its
        compiled trees (a ctypes library) could not be copied anyway."""
        return self

    def __init__(self, booster_or_path, backend: str = "auto"):
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        booster, self.source = _load_booster(booster_or_path)
        self.n_features, self.n_classes = _model_info(booster)
        # Own copy, pinned to one thread (a 1 kHz loop must not wake a thread pool on 2 cores);
        # the caller's Booster is left untouched.
        self._booster = booster.copy()
        self._booster.set_param({"nthread": 1})
        self._row_shape = (self.n_features,)
        self._runner: _XGBoostRunner | _CompiledRunner | _OnnxRunner = _XGBoostRunner(self._booster)
        self.fallback_reason: str | None = None
        self.max_verify_error: float | None = None
        self.backend = "xgboost"
        reasons = []
        for name, build in (("compiled", self._build_compiled), ("onnx", self._build_onnx)):
            if backend not in ("auto", name):
                continue
            if name == "onnx" and not onnx_available():
                why = "not installed (the optional extra: pip install -e '.[onnx]')"
                if backend == name:
                    raise ConversionError(f"onnx backend for {self.source}: onnxruntime/onnxmltools {why}")
                reasons.append(f"onnx: {why}")
                continue
            try:
                self._runner = self._verified(build())
                self.backend = name
                break
            except Exception as e:  # noqa: BLE001 - any converter/compiler/runtime failure means "not this one"
                if backend == name:
                    if isinstance(e, ConversionError):
                        raise
                    raise ConversionError(f"{name} backend for {self.source} failed: {e!r}") from e
                reasons.append(f"{name}: {type(e).__name__}: {e}")
                self.max_verify_error = None
        if reasons:
            self.fallback_reason = "; ".join(reasons)
            log.warning("classifier for %s: %s; using the %s backend", self.source, self.fallback_reason, self.backend)
        else:
            log.info("classifier for %s: %s backend%s", self.source, self.backend,
                     "" if self.max_verify_error is None else
                     f" (max |p - p_xgboost| {self.max_verify_error:.2g} on {_N_PROBE} probe rows)")
        self._one = self._runner.one_list

    def _build_compiled(self) -> _CompiledRunner:
        return _CompiledRunner(self._booster, self.n_features, self.n_classes)

    def _build_onnx(self) -> _OnnxRunner:
        return _OnnxRunner(booster_to_onnx(self._booster, self.n_features), self.n_features, self.n_classes)

    def _verified(self, runner):
        """Load-time exactness check, batch and single-row paths, against XGBoost itself."""
        X = _probe_rows(_thresholds(self._booster, self.n_features), self.n_features)
        ref = self._booster.inplace_predict(X)
        err = float(np.max(np.abs(runner.batch(X) - ref)))
        err1 = float(max(np.max(np.abs(runner.one(X[i]) - ref[i])) for i in range(32)))
        self.max_verify_error = max(err, err1)
        if not self.max_verify_error <= VERIFY_ATOL:       # also catches NaN
            raise ConversionError(f"{type(runner).__name__} disagrees with XGBoost by {self.max_verify_error:.3g} "
                                  f"(> {VERIFY_ATOL}) on probe rows")
        return runner

    def predict_proba_one(self, x) -> list[float]:
        """One row (a sequence of n_features numbers) -> n_classes probabilities as Python floats.
        The monitor's per-sample call: no numpy on the compiled path."""
        if len(x) != self.n_features:
            raise ValueError(f"expected a row of {self.n_features} features, got {len(x)}")
        return self._one(x)

    def predict_proba(self, x) -> np.ndarray:
        """(n_features,) -> (n_classes,), or (k, n_features) -> (k, n_classes), float32."""
        x = np.asarray(x)
        if x.ndim == 1:
            if x.shape != self._row_shape:
                raise ValueError(f"expected a row of {self.n_features} features, got shape {x.shape}")
            return self._runner.one(x)
        if x.ndim == 2:
            if x.shape[1] != self.n_features:
                raise ValueError(f"expected (k, {self.n_features}) features, got shape {x.shape}")
            if x.shape[0] == 0:
                return np.empty((0, self.n_classes), np.float32)
            return self._runner.batch(x)
        raise ValueError(f"expected shape ({self.n_features},) or (k, {self.n_features}), got {x.shape}")

    def predict_state(self, x) -> int | np.ndarray:
        """Most probable ventilation state, 1..n_classes (argmax + 1): an int for one row."""
        p = self.predict_proba(x)
        if p.ndim == 1:
            return int(p.argmax()) + 1
        return p.argmax(axis=1) + 1

    def __repr__(self) -> str:
        return (f"Classifier({self.source!r}, backend={self.backend!r}, "
                f"n_features={self.n_features}, n_classes={self.n_classes})")
