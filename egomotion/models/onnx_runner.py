"""Run the exported networks with onnxruntime on the CPU."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..concurrency import available_cores


def _session(model: bytes | str | Path, threads: int | None):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.intra_op_num_threads = threads or min(available_cores(), 8)
    options.inter_op_num_threads = 1
    # No spin-waiting between runs: the spinning threads took the cores that the geometry, the frame reader
    # and the other network need (both networks at 448x128 on 2 cores: 40 ms spinning, 21 ms not).
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    source = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(source, sess_options=options, providers=["CPUExecutionProvider"])


# Sessions a forked process replaced (OnnxNetworks.reopen): their thread pools' threads exist only in the parent,
# so destroying them in the child could wait on threads that are not there. Kept until the process ends.
_left_by_the_parent: list = []


class OnnxNetworks:
    """The flow and disparity networks as onnxruntime sessions.

    ``flow(image0, image1)`` -> (N, 2, H, W) and ``disparity(image)`` -> (N, 2, H, W), float32 NCHW in,
    float32 out (pixels). ``models`` maps ``flow``/``disparity`` to serialized models or ``.onnx`` paths.
    """

    def __init__(self, models: dict[str, bytes | str | Path], threads: int | None = None) -> None:
        missing = {"flow", "disparity"} - set(models)
        if missing:
            raise ValueError(f"ONNX models missing: {sorted(missing)}")
        self._models = {name: models[name] for name in ("flow", "disparity")}  # kept for reopen()
        self._flow = _session(self._models["flow"], threads)
        self._disparity = _session(self._models["disparity"], threads)

    def reopen(self, threads: int | None) -> None:
        """New sessions with ``threads`` intra-op threads, for a forked process: the parent's sessions queue work
        for thread-pool threads that exist only in the parent (onnxruntime takes it back and runs it on the
        caller, measured here, but that is not a documented guarantee) and have the parent's thread count."""
        _left_by_the_parent.extend((self._flow, self._disparity))
        self._flow = _session(self._models["flow"], threads)
        self._disparity = _session(self._models["disparity"], threads)

    def flow(self, image0: np.ndarray, image1: np.ndarray) -> np.ndarray:
        return self._flow.run(["flow"], {"image0": np.ascontiguousarray(image0, np.float32),
                                         "image1": np.ascontiguousarray(image1, np.float32)})[0]

    def disparity(self, image: np.ndarray) -> np.ndarray:
        return self._disparity.run(["disparity"], {"image": np.ascontiguousarray(image, np.float32)})[0]
