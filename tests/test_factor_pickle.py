"""Our factors pickle inside a graph, and optimize() finds and reports the vectorised path."""

from __future__ import annotations

import copy
import pickle
import warnings

import gtsam
import numpy as np
import pytest

from singlelink import factors
from singlelink.factors import (
    FactorGraph,
    PlanarOdometryFactor,
    PolarAnchorFactor,
    SingleRangeFactor,
    SlowPathWarning,
)
from tests.test_vectorized import _mixed_graph

X = gtsam.symbol_shorthand.X


def _one_of_each() -> tuple[list[gtsam.NonlinearFactor], gtsam.Values]:
    huber = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(1.345), gtsam.noiseModel.Isotropic.Sigma(1, 0.3)
    )
    b, k, a = gtsam.symbol("b", 0), gtsam.symbol("k", 0), gtsam.symbol("a", 0)
    made = [
        SingleRangeFactor(X(1), (10.0, 5.0), 9.1, huber, b, (0.3, -0.1), k),
        PolarAnchorFactor(a, X(1), 7.5, gtsam.noiseModel.Isotropic.Sigma(1, 0.5), X(0), b),
        PlanarOdometryFactor(
            X(0), X(1), gtsam.Pose2(1.0, 0.1, 0.05), gtsam.noiseModel.Diagonal.Sigmas([0.1] * 3)
        ),
    ]
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose2(0.2, -0.1, 0.3))
    values.insert(X(1), gtsam.Pose2(1.4, 0.2, 0.4))
    values.insert(b, np.array([0.4]))
    values.insert(k, np.array([0.02]))
    values.insert(a, np.array([8.0, 0.5]))
    return made, values


@pytest.mark.parametrize("index", [0, 1, 2])
def test_each_factor_pickles_inside_a_graph_with_the_same_error(index: int) -> None:
    made, values = _one_of_each()
    graph = FactorGraph()
    graph.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(), gtsam.noiseModel.Unit.Create(3)))
    graph.add(made[index])
    back = pickle.loads(pickle.dumps(graph))
    assert isinstance(back, FactorGraph) and back.size() == 2
    assert type(back.at(1)) is type(made[index])
    assert back.error(values) == graph.error(values)
    np.testing.assert_array_equal(
        back.at(1).unwhitenedError(values), made[index].unwhitenedError(values)
    )
    assert list(back.at(1).keys()) == list(made[index].keys())


def test_factors_copy_and_pickle_alone() -> None:
    made, values = _one_of_each()
    for f in made:
        for other in (pickle.loads(pickle.dumps(f)), copy.deepcopy(f)):
            assert type(other) is type(f)
            assert other.error(values) == f.error(values)


def test_a_bare_custom_factor_is_refused_with_its_index() -> None:
    graph = FactorGraph()
    plain = gtsam.NonlinearFactorGraph()
    plain.add(SingleRangeFactor(X(0), (3.0, 4.0), 5.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
    graph.push_back(plain.at(0))  # the Python object is gone: a bare CustomFactor
    with pytest.raises(TypeError, match="factor 0"):
        pickle.dumps(graph)


def test_a_pickled_graph_optimises_to_the_same_answer_on_the_vectorised_path() -> None:
    graph, values = _mixed_graph(3, n=40, kinds=["gaussian", "full", "huber", "cauchy"])
    back = pickle.loads(pickle.dumps(graph))
    assert back.error(values) == pytest.approx(graph.error(values), rel=1e-14)
    a, b = factors.optimize(graph, values), factors.optimize(back, values)
    assert a.path == b.path == "vectorized"
    assert a.iterations == b.iterations and a.error == pytest.approx(b.error, rel=1e-12)


def test_a_noise_model_gtsam_cannot_pickle_is_refused() -> None:
    """GTSAM's Tukey estimator does not survive its own pickling: refused, not mis-copied."""
    graph, _ = _mixed_graph(3, n=6)  # holds Tukey-robust factors of ours and of GTSAM's
    with pytest.raises(TypeError, match="Tukey"):
        pickle.dumps(graph)


def test_optimize_on_a_plain_graph_reports_the_path_it_ran() -> None:
    graph, values = _mixed_graph(5, n=40)
    held = [graph.at(i) for i in range(graph.size())]  # the caller keeps every factor
    plain = gtsam.NonlinearFactorGraph()
    for f in held:
        plain.add(f)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fast = factors.optimize(plain, values)
    assert fast.path == "vectorized"
    del held, graph  # now plain.at(i) hands back bare CustomFactors
    with pytest.warns(SlowPathWarning, match="FactorGraph"):
        slow = factors.optimize(plain, values)
    assert slow.path == "gtsam"
    assert slow.error == pytest.approx(fast.error, rel=1e-6)
