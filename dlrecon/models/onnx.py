"""User-supplied ONNX models through onnxruntime, with one-line errors that name the config option."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from dlrecon.errors import DlreconError


class OnnxModel:
    """An onnxruntime session on the CPU (or CUDA when onnxruntime has it), single-input.

    `option` names the config key that points at the file (e.g. "precompute.segmenter_model"), for errors.
    """

    def __init__(self, path: Optional[str | Path], option: str, threads: int = 1):
        if not path:
            raise DlreconError(f"{option}: no model file given (set {option}=PATH to an .onnx file)")
        path = Path(path).expanduser()
        if not path.is_file():
            raise DlreconError(f"{option}: file not found: {path}")
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(1, threads)
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        providers = [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in ort.get_available_providers()]
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=providers)
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidProtobuf types with long C++ messages
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise DlreconError(f"{option}: cannot load ONNX model {path}: {first[:200]}") from None
        self.path = path
        self.option = option
        inputs = self.session.get_inputs()
        if len(inputs) != 1:
            raise DlreconError(f"{option}: {path.name} has {len(inputs)} inputs, expected one image input")
        self.input = inputs[0]
        self.outputs = self.session.get_outputs()

    @property
    def input_shape(self) -> list:
        """The declared input shape; dynamic dimensions are strings or None."""
        return list(self.input.shape)

    def fixed_hw(self) -> Optional[tuple[int, int]]:
        """(H, W) when the model declares a fixed spatial input size, else None."""
        shape = self.input_shape
        if len(shape) == 4 and isinstance(shape[2], int) and isinstance(shape[3], int):
            return shape[2], shape[3]
        return None

    def metadata(self) -> dict[str, str]:
        return dict(self.session.get_modelmeta().custom_metadata_map)

    def run(self, x: np.ndarray) -> list[np.ndarray]:
        try:
            return self.session.run(None, {self.input.name: x.astype(np.float32)})
        except Exception as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise DlreconError(f"{self.option}: running {self.path.name} on input {tuple(x.shape)} failed: "
                               f"{first[:200]}") from None


def image_tensor(rgb: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3] RGB -> float32 [1, 3, H, W] in [0, 1]."""
    return np.ascontiguousarray(rgb.transpose(2, 0, 1)[None], dtype=np.float32) / 255.0
