"""The ONNX policy: agrees with a numpy reference, refuses non-finite data, runs single-threaded."""

from __future__ import annotations

import math

import numpy as np
import pytest
from onnx import TensorProto, helper

from tests.fixtures.bundles import controller_action, controller_model, onnx_model
from vcrl.core.errors import BundleError, RuntimeFault
from vcrl.core.observation import observe
from vcrl.runtime.policy import Policy

LOW, HIGH = (0.0, -1.0), (2.0, 1.0)


def _observations(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return observe(
        rng.uniform(-30, 30, n), rng.uniform(-20, 20, n), rng.uniform(-math.pi, math.pi, n),
        rng.uniform(0, 2, n), rng.uniform(-1, 1, n),
        rng.uniform(-30, 30, n), rng.uniform(-20, 20, n), rng.uniform(-math.pi, math.pi, n),
    )


def test_act_and_act_batch_equal_the_numpy_reference() -> None:
    policy = Policy(controller_model(LOW, HIGH), name="controller")
    obs = _observations(500)
    expected = controller_action(obs, LOW, HIGH)
    np.testing.assert_allclose(policy.act_batch(obs), expected, rtol=0, atol=2e-6)
    singles = np.array([policy.act(o) for o in obs])
    np.testing.assert_allclose(singles, expected, rtol=0, atol=2e-6)
    assert all(type(a) is float for a in policy.act(obs[0]))
    # The actions span the range, so the comparison covers the squashing, not only a flat corner.
    assert expected[:, 0].min() < 0.3 and expected[:, 0].max() > 1.7 and expected[:, 1].min() < -0.9


def test_fixed_batch_of_one_model_works_in_batches_too() -> None:
    policy = Policy(controller_model(LOW, HIGH, input_shape=(1, 8), output_shape=(1, 2)), name="fixed")
    obs = _observations(20, seed=1)
    assert not policy.batch_dynamic
    np.testing.assert_allclose(policy.act_batch(obs), controller_action(obs, LOW, HIGH), rtol=0, atol=2e-6)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e39])
@pytest.mark.parametrize("index", [0, 7])
def test_non_finite_observation_is_a_fault(bad: float, index: int) -> None:
    policy = Policy(controller_model(LOW, HIGH), name="controller")
    obs = np.zeros(8)
    obs[index] = bad
    with np.errstate(over="ignore"), pytest.raises(RuntimeFault, match="controller: observation is not finite"):
        policy.act(obs)
    batch = np.zeros((3, 8))
    batch[2, index] = bad
    with np.errstate(over="ignore"), pytest.raises(RuntimeFault, match="observation 2 is not finite"):
        policy.act_batch(batch)
    # A fault leaves the policy usable: the next finite observation acts normally.
    assert policy.act(np.zeros(8)) == tuple(controller_action(np.zeros(8), LOW, HIGH).tolist())


def _overflowing_model() -> bytes:
    """action = obs @ W with W = 3e38: finite inputs above 1 give inf."""
    weights = helper.make_tensor("W", TensorProto.FLOAT, [8, 2], [3e38] * 16)
    return onnx_model([helper.make_node("Gemm", ["obs", "W"], ["action"])], [weights])


def test_non_finite_action_is_a_fault() -> None:
    policy = Policy(_overflowing_model(), name="overflow")
    assert policy.act(np.zeros(8)) == (0.0, 0.0)
    with pytest.raises(RuntimeFault, match="overflow: action is not finite"):
        policy.act(np.full(8, 2.0))
    with pytest.raises(RuntimeFault, match="overflow: action 1 is not finite"):
        policy.act_batch(np.stack([np.zeros(8), np.full(8, 2.0)]))


def test_action_outside_the_bounds_is_a_fault_when_bounds_are_given() -> None:
    raw = controller_model(LOW, HIGH, clipped=False)
    far_ahead = observe(0.0, 0.0, 0.0, 0.0, 0.0, 40.0, 0.0, 0.0)
    assert Policy(raw, name="raw").act(far_ahead)[0] > HIGH[0]
    with pytest.raises(RuntimeFault, match=r"bounded: action \[31\.0, 0\.0\] outside the bounds"):
        Policy(raw, name="bounded", low=LOW, high=HIGH).act(far_ahead)


def test_contract_errors_name_the_model() -> None:
    weights = helper.make_tensor("W", TensorProto.FLOAT, [8, 2], [0.0] * 16)
    model = onnx_model([helper.make_node("Gemm", ["x", "W"], ["action"])], [weights], input_name="x")
    with pytest.raises(BundleError, match=r"some/model\.onnx: inputs: expected exactly one input named 'obs'"):
        Policy(model, name="some/model.onnx")


def test_session_is_tuned_for_single_sample_latency() -> None:
    options = Policy(controller_model(LOW, HIGH), name="controller").session.get_session_options()
    assert (options.intra_op_num_threads, options.inter_op_num_threads) == (1, 1)
    assert options.execution_mode.name == "ORT_SEQUENTIAL"
    assert options.graph_optimization_level.name == "ORT_ENABLE_ALL"
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"


def test_act_runs_the_native_binding_and_matches_the_public_run() -> None:
    policy = Policy(controller_model(LOW, HIGH), name="controller")
    # The per-call wrapper is skipped for the CPU provider: the native binding's own method is what runs.
    assert policy._run_bound.func.__self__ is policy.session._sess  # type: ignore[attr-defined]
    for obs in _observations(50, seed=3):
        fast = policy.act(obs)
        policy.session.run_with_iobinding(policy._binding)
        assert fast == tuple(policy._output_row.tolist())
        assert fast == tuple(policy.session.run(["action"], {"obs": obs[None, :]})[0][0].tolist())


def test_loads_from_a_path(tmp_path: object) -> None:
    from pathlib import Path

    path = Path(str(tmp_path)) / "c0.onnx"
    path.write_bytes(controller_model(LOW, HIGH, subtask_id="c0"))
    policy = Policy(path, name=str(path))
    assert policy.metadata == {"vcrl.subtask_id": "c0", "vcrl.obs_version": "vcrl.obs/1"}
