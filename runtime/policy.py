"""One subtask policy: an ONNX Runtime session tuned for single-sample latency.

The graph's contract (`vcrl.core.observation`): one input `obs`, float32 [batch, 8] (batch
dynamic or 1), one output `action`, float32 [batch, 2], the physical (v, omega)
already mapped and clipped to the action bounds. `Policy` checks the contract
when it is built and raises `BundleError` naming the model and the field.

`act` is the 80 Hz path: the observation is copied into a preallocated (1, 8)
buffer that is bound to the session once (IOBinding), so a call allocates no
tensors. Measured on this VM (benchmarks/bench_inference.py) IOBinding beats
`session.run` by about 2 us at p50 and `run_with_ort_values` by far more, so it
is the one used. A `Policy` is not thread-safe: the buffers are shared by calls.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt
import onnxruntime as ort

from vcrl.core.errors import BundleError, RuntimeFault
from vcrl.core.observation import ACTION_DIM, OBS_DIM

INPUT_NAME = "obs"
OUTPUT_NAME = "action"
_FLOAT_TENSOR = "tensor(float)"


def session_options() -> ort.SessionOptions:
    """Options for one robot's single-sample inference: one thread, no spinning.

    Spinning threads would burn the core the 80 Hz loop and the MAVLink link
    share; with one sample per call there is nothing to parallelise.
    """
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.add_session_config_entry("session.inter_op.allow_spinning", "0")
    # Warnings (e.g. about unused initializers) would reach the robot's log as noise.
    options.log_severity_level = 3
    return options


def _bound_run(session: ort.InferenceSession, binding: ort.IOBinding) -> Callable[[], object]:
    """One bound inference as a call without arguments.

    `InferenceSession.run_with_iobinding` checks for WebGPU graph capture on every call
    (two extra calls into the C++ session) before it runs the native binding; with the
    CPU provider that check never applies. Skipping it: 5.7 instead of 7.5 us per run of
    the test bundle's model on this VM, warm (the `inference` figures of
    benchmarks/bench_tick.py compare the two in the tick). Its native objects are private
    attributes, so when an onnxruntime lacks them the public method is used.
    """
    native_session = getattr(session, "_sess", None)
    native_binding = getattr(binding, "_iobinding", None)
    run = getattr(native_session, "run_with_iobinding", None)
    if run is None or native_binding is None or session.get_providers() != ["CPUExecutionProvider"]:
        return functools.partial(session.run_with_iobinding, binding)
    return functools.partial(run, native_binding, None)


def _contract_error(model: str, field: str, expected: str, got: object) -> BundleError:
    msg = f"{model}: {field}: expected {expected}, got {got!r}"
    return BundleError(msg)


def _check_shape(model: str, field: str, shape: Sequence[object], width: int) -> bool:
    """Check a [batch, width] shape; return whether the batch dimension is dynamic."""
    if len(shape) != 2 or shape[1] != width:
        raise _contract_error(model, field, f"[batch, {width}]", list(shape))
    batch = shape[0]
    if isinstance(batch, int):
        if batch != 1:
            raise _contract_error(model, field, f"[batch, {width}] with a dynamic batch or 1", list(shape))
        return False
    return True


class Policy:
    """A loaded subtask policy: `act(obs) -> (v, omega)` at single-sample latency.

    `model` is the ONNX file's bytes or its path; `name` is how errors name it
    (the bundle passes the file's path). When `low`/`high` are given, `act`
    treats an action outside them as a fault too: the graph is supposed to clip.
    """

    def __init__(
        self,
        model: bytes | str | os.PathLike[str],
        *,
        name: str,
        low: Sequence[float] | None = None,
        high: Sequence[float] | None = None,
    ) -> None:
        self.name = name
        source = model if isinstance(model, bytes) else os.fspath(model)
        try:
            self.session = ort.InferenceSession(source, session_options(), providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped exceptions
            first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            msg = f"{name}: not a loadable ONNX model: {first_line}"
            raise BundleError(msg) from exc
        self.batch_dynamic = self._check_contract()
        try:
            self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        except UnicodeDecodeError as exc:  # hostile or corrupt bytes in metadata_props
            msg = f"{name}: metadata_props: expected UTF-8 text, got undecodable bytes ({exc.reason})"
            raise BundleError(msg) from exc

        # Float32 rounding of the bounds, so a bound like 0.1 compares as the graph sees it.
        self._low = tuple(float(np.float32(b)) for b in low) if low is not None else None
        self._high = tuple(float(np.float32(b)) for b in high) if high is not None else None

        self._input = np.zeros((1, OBS_DIM), dtype=np.float32)
        self._input_row = self._input[0]
        self._output = np.zeros((1, ACTION_DIM), dtype=np.float32)
        self._output_row = self._output[0]
        self._binding = self.session.io_binding()
        self._binding.bind_cpu_input(INPUT_NAME, self._input)
        self._binding.bind_output(
            OUTPUT_NAME, "cpu", 0, np.float32, list(self._output.shape), self._output.ctypes.data
        )
        self._run_bound = _bound_run(self.session, self._binding)

    def _check_contract(self) -> bool:
        inputs = self.session.get_inputs()
        outputs = self.session.get_outputs()
        if [i.name for i in inputs] != [INPUT_NAME]:
            raise _contract_error(self.name, "inputs", f"exactly one input named {INPUT_NAME!r}", [i.name for i in inputs])
        if [o.name for o in outputs] != [OUTPUT_NAME]:
            raise _contract_error(
                self.name, "outputs", f"exactly one output named {OUTPUT_NAME!r}", [o.name for o in outputs]
            )
        if inputs[0].type != _FLOAT_TENSOR:
            raise _contract_error(self.name, f"input {INPUT_NAME}.type", _FLOAT_TENSOR, inputs[0].type)
        if outputs[0].type != _FLOAT_TENSOR:
            raise _contract_error(self.name, f"output {OUTPUT_NAME}.type", _FLOAT_TENSOR, outputs[0].type)
        batch_dynamic = _check_shape(self.name, f"input {INPUT_NAME}.shape", inputs[0].shape, OBS_DIM)
        _check_shape(self.name, f"output {OUTPUT_NAME}.shape", outputs[0].shape, ACTION_DIM)
        return batch_dynamic

    def act(self, obs: npt.ArrayLike) -> tuple[float, float]:
        """(v, omega) for one observation of 8 values; `RuntimeFault` if input or output is not finite."""
        self._input_row[:] = obs
        # The float64 sum of float32 values cannot overflow, so it is finite exactly when all are;
        # cheaper than np.isfinite(...).all() and, unlike numpy, silent about NaN and inf.
        if not math.isfinite(sum(self._input_row.tolist())):
            msg = f"{self.name}: observation is not finite: {self._input_row.tolist()}"
            raise RuntimeFault(msg)
        try:
            self._run_bound()
        except Exception as exc:  # onnxruntime's own exception types; the daemon stops on RuntimeFault
            msg = f"{self.name}: inference failed: {exc}"
            raise RuntimeFault(msg) from exc
        v, omega = self._output_row.tolist()
        if not (math.isfinite(v) and math.isfinite(omega)):
            msg = f"{self.name}: action is not finite: {[v, omega]} for observation {self._input_row.tolist()}"
            raise RuntimeFault(msg)
        if self._low is not None and self._high is not None and not (
            self._low[0] <= v <= self._high[0] and self._low[1] <= omega <= self._high[1]
        ):
            msg = (
                f"{self.name}: action {[v, omega]} outside the bounds low={list(self._low)} "
                f"high={list(self._high)} for observation {self._input_row.tolist()}"
            )
            raise RuntimeFault(msg)
        return v, omega

    def act_batch(self, obs: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Actions (N, 2) for observations (N, 8); `RuntimeFault` on non-finite input or output.

        Does not check the bounds (callers that need to, like the bundle's smoke
        test, compare themselves and report in their own terms).
        """
        batch = np.ascontiguousarray(obs, dtype=np.float32)
        if batch.ndim != 2 or batch.shape[1] != OBS_DIM:
            msg = f"{self.name}: act_batch: expected observations of shape (N, {OBS_DIM}), got {batch.shape}"
            raise ValueError(msg)
        if not np.isfinite(batch).all():
            bad = int(np.flatnonzero(~np.isfinite(batch).all(axis=1))[0])
            msg = f"{self.name}: observation {bad} is not finite: {batch[bad].tolist()}"
            raise RuntimeFault(msg)
        try:
            if self.batch_dynamic:
                actions = np.asarray(self.session.run([OUTPUT_NAME], {INPUT_NAME: batch})[0], dtype=np.float32)
            else:
                actions = np.concatenate(
                    [self.session.run([OUTPUT_NAME], {INPUT_NAME: row[None, :]})[0] for row in batch]
                ).astype(np.float32, copy=False)
        except Exception as exc:
            msg = f"{self.name}: inference failed: {exc}"
            raise RuntimeFault(msg) from exc
        if actions.shape != (batch.shape[0], ACTION_DIM):
            msg = f"{self.name}: action shape: expected {(batch.shape[0], ACTION_DIM)}, got {actions.shape}"
            raise RuntimeFault(msg)
        if not np.isfinite(actions).all():
            bad = int(np.flatnonzero(~np.isfinite(actions).all(axis=1))[0])
            msg = f"{self.name}: action {bad} is not finite: {actions[bad].tolist()} for {batch[bad].tolist()}"
            raise RuntimeFault(msg)
        return actions
