"""The scikit-learn contract of the estimators over descriptors and cells:
``SVMClassifier`` and ``CNNClassifier`` are ``BaseEstimator`` /
``ClassifierMixin`` s, so ``clone``, ``get_params`` / ``set_params``,
``cross_val_score`` and ``GridSearchCV`` work on them and give what a
hand-written loop over the same folds gives. (``KNNClassifier``'s contract is
tested in test_classify_knn.py; ``TerrainClassifier`` is bound to a live
library and is not a fit(X, y) estimator, see its docstring.)"""

import inspect

import numpy as np
import pytest
import torch
from sklearn.base import BaseEstimator, clone, is_classifier
from sklearn.metrics import accuracy_score, log_loss
from sklearn.model_selection import GridSearchCV, StratifiedKFold, cross_val_predict, cross_val_score
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.svm import SVC

from asas_torch.classify.svm import SVMClassifier


def _descriptors(n_per_class: int = 30, seed: int = 0):
    """Three overlapping classes in 6 dimensions whose bins differ in scale
    (as descriptor bins do), so C matters."""
    rng = np.random.default_rng(seed)
    y = np.repeat(np.arange(3), n_per_class)
    X = rng.normal(size=(len(y), 6))
    X[:, 0] += 1.2 * y
    X[:, 1] += 0.8 * (y == 2)
    X *= np.array([1.0, 10.0, 0.01, 1.0, 100.0, 1.0])
    return X, y


def _init_params(cls) -> list[str]:
    return [p for p in inspect.signature(cls.__init__).parameters if p != "self"]


# ------------------------------------------------------------------------ SVM


def test_svm_is_a_classifier_whose_params_are_its_init_arguments():
    svm = SVMClassifier(kernel="rbf", C=0.5, gamma=0.1, class_weight=None)
    assert isinstance(svm, BaseEstimator) and is_classifier(svm)
    assert svm.get_params() == {"kernel": "rbf", "C": 0.5, "gamma": 0.1, "class_weight": None}
    assert sorted(svm.get_params()) == sorted(_init_params(SVMClassifier))


def test_svm_init_stores_verbatim_and_fit_checks():
    bad = SVMClassifier(kernel="sigmoid-ish")  # no validation in __init__ (scikit-learn's rule)
    assert bad.kernel == "sigmoid-ish"
    X, y = _descriptors()
    with pytest.raises(ValueError, match="svm kernel: 'sigmoid-ish' is not one of rbf, linear, poly"):
        bad.fit(X, y)


def test_svm_clone_gives_equal_params_and_an_unfitted_copy():
    X, y = _descriptors()
    svm = SVMClassifier(kernel="rbf", C=2.0).fit(X, y)
    copy = clone(svm)
    assert copy is not svm and copy.get_params() == svm.get_params()
    assert not hasattr(copy, "model_") and not hasattr(copy, "classes_")
    with pytest.raises(RuntimeError, match="call fit"):
        copy.predict(X)
    assert np.array_equal(copy.fit(X, y).predict(X), svm.predict(X))


def test_svm_set_params_round_trip():
    svm = SVMClassifier()
    params = {"kernel": "poly", "C": 7.0, "gamma": "auto", "class_weight": None}
    assert svm.set_params(**params) is svm
    assert svm.get_params() == params
    assert SVMClassifier(**svm.get_params()).get_params() == params
    with pytest.raises(ValueError, match="Invalid parameter"):
        svm.set_params(degree=3)


def test_svm_learns_sklearn_style_state():
    X, y = _descriptors()
    svm = SVMClassifier().fit(X, y, n_classes=4)
    assert np.array_equal(svm.classes_, np.arange(4)) and svm.n_classes_ == 4
    assert np.array_equal(svm.present_, [0, 1, 2])
    assert svm.score(X, y) == accuracy_score(y, svm.predict(X))


def test_svm_cross_val_predict_equals_the_reference_pipeline():
    # Independent reference: scikit-learn's own scaler + SVC with the same settings.
    X, y = _descriptors()
    cv = StratifiedKFold(3, shuffle=True, random_state=0)
    ours = cross_val_predict(SVMClassifier(kernel="linear", C=3.0), X, y, cv=cv)
    ref = make_pipeline(StandardScaler(), SVC(kernel="linear", C=3.0, class_weight="balanced",
                                              decision_function_shape="ovr"))
    assert np.array_equal(ours, cross_val_predict(ref, X, y, cv=cv))


def test_svm_cross_val_score_equals_a_manual_loop():
    X, y = _descriptors()
    cv = StratifiedKFold(4, shuffle=True, random_state=1)
    scores = cross_val_score(SVMClassifier(kernel="rbf", C=1.0), X, y, cv=cv)
    manual = [accuracy_score(y[te], SVMClassifier(kernel="rbf", C=1.0).fit(X[tr], y[tr]).predict(X[te]))
              for tr, te in cv.split(X, y)]
    np.testing.assert_array_equal(scores, manual)
    # A probability scorer reads classes_ and predict_proba: the same as by hand.
    nll = cross_val_score(SVMClassifier(kernel="rbf"), X, y, cv=cv, scoring="neg_log_loss")
    manual = [-log_loss(y[te], SVMClassifier(kernel="rbf").fit(X[tr], y[tr]).predict_proba(X[te]), labels=[0, 1, 2])
              for tr, te in cv.split(X, y)]
    np.testing.assert_allclose(nll, manual, rtol=1e-6)


def test_svm_grid_search_over_C_equals_a_manual_loop():
    X, y = _descriptors()
    cv = StratifiedKFold(3, shuffle=True, random_state=2)
    grid = [0.001, 0.05, 1.0, 30.0]
    search = GridSearchCV(SVMClassifier(kernel="rbf"), {"C": grid}, cv=cv).fit(X, y)
    manual = []
    for C in grid:
        folds = [accuracy_score(y[te], SVMClassifier(kernel="rbf", C=C).fit(X[tr], y[tr]).predict(X[te]))
                 for tr, te in cv.split(X, y)]
        manual.append(np.mean(folds))
    np.testing.assert_allclose(search.cv_results_["mean_test_score"], manual, rtol=0, atol=1e-12)
    assert len(set(np.round(manual, 9))) > 1  # C matters on these data, so the choice is a real one
    best = grid[int(np.argmax(manual))]  # first of equal scores, as GridSearchCV ranks
    assert search.best_params_ == {"C": best}
    refit = SVMClassifier(kernel="rbf", C=best).fit(X, y)
    assert np.array_equal(search.predict(X), refit.predict(X))
    assert search.best_estimator_ is not search.estimator and not hasattr(search.estimator, "model_")


# ------------------------------------------------------------------------ CNN


def _cells(n: int, seed: int):
    """Smooth stripes (class 0) against white noise (class 1), 16x16, same mean."""
    g = torch.Generator().manual_seed(seed)
    yy = torch.arange(16).float().view(1, 16, 1)
    stripes = 0.5 + 0.1 * torch.sin(yy / 2 + torch.rand(n, 1, 1, generator=g) * 6.28).expand(n, 16, 16)
    noise = 0.5 + 0.2 * (torch.rand(n, 16, 16, generator=g) - 0.5)
    return torch.cat([stripes, noise]).unsqueeze(1), np.repeat([0, 1], n)


@pytest.fixture(scope="module")
def cnn_module():
    pytest.importorskip("lightning")
    pytest.importorskip("kornia")
    from asas_torch.classify import cnn

    return cnn


#: A tiny configuration: one epoch, no validation split (a few seconds a fit).
TINY = {"epochs": 1, "batch_size": 8, "val_fraction": 0.0, "width": 4, "augment": ("flip",), "seed": 3}


def test_cnn_params_clone_and_set_params(cnn_module):
    CNN = cnn_module.CNNClassifier
    clf = CNN(**TINY)
    assert isinstance(clf, BaseEstimator) and is_classifier(clf)
    assert sorted(clf.get_params()) == sorted(_init_params(CNN))
    copy = clone(clf)
    assert copy.get_params() == clf.get_params() and copy is not clf
    assert not hasattr(copy, "model_")
    params = {**copy.get_params(), "lr": 0.01, "patience": 2, "log_dir": "runs/x"}
    assert copy.set_params(lr=0.01, patience=2, log_dir="runs/x").get_params() == params
    with pytest.raises(RuntimeError, match="not fitted"):
        copy.predict(torch.zeros(2, 1, 16, 16))
    bad = CNN(epochs=0)  # stored as given; fit refuses it by name
    assert bad.epochs == 0
    with pytest.raises(ValueError, match="epochs must be an integer >= 1, got 0"):
        bad.fit(*_cells(4, 0))


def test_cnn_cross_val_score_equals_a_manual_loop_and_clones_are_unfitted(cnn_module, tmp_path):
    # Seeded CPU training is bit-reproducible, so the scores must be equal exactly.
    CNN = cnn_module.CNNClassifier
    x, y = _cells(12, seed=0)
    cv = StratifiedKFold(2, shuffle=True, random_state=0)
    proto = CNN(**TINY)
    scores = cross_val_score(proto, x, y, cv=cv)
    assert not hasattr(proto, "model_")  # cross_val_score fits clones
    manual, fitted = [], None
    for tr, te in cv.split(np.zeros(len(y)), y):
        fitted = CNN(**TINY).fit(x[tr], y[tr])
        pred = fitted.predict(x[te])
        assert pred.shape == (len(te),) and set(pred.tolist()) <= set(fitted.classes_.tolist())
        manual.append(accuracy_score(y[te], pred.numpy()))
    np.testing.assert_array_equal(scores, manual)
    assert np.array_equal(fitted.classes_, [0, 1]) and fitted.classes == ["0", "1"]
    refit = clone(fitted)
    assert not hasattr(refit, "model_") and refit.get_params() == fitted.get_params()
    # A checkpoint keeps the params: the loaded classifier's are the saved one's.
    loaded = CNN.load(fitted.save(tmp_path / "cnn.ckpt"))
    assert loaded.get_params() == {**fitted.get_params(), "augment": tuple(TINY["augment"])}
    assert np.array_equal(loaded.classes_, fitted.classes_) and loaded.classes == fitted.classes
