"""Tiny ONNX models built in torch and exported by the tests: a YOLOv8-seg-layout segmenter, a depth model and an
image embedder. None is trained; each computes a known function of its input."""

from __future__ import annotations

from pathlib import Path

import torch


class TinyYoloSeg(torch.nn.Module):
    """Input [1, 3, S, S]. One prototype lights up where the pixel is red; anchor 0 detects class 1 ("box")
    with box `box` (cx, cy, w, h in input pixels) and mask coefficient 1 on that prototype; anchor 1 is a
    low-score detection that must be filtered out."""

    def __init__(self, size: int, box: tuple[float, float, float, float], nc: int = 2, nm: int = 4):
        super().__init__()
        self.size, self.nc, self.nm = size, nc, nm
        det = torch.zeros(4 + nc + nm, 2)
        det[:4, 0] = torch.tensor(box)
        det[4 + 1, 0] = 0.9
        det[4 + nc, 0] = 1.0
        det[:4, 1] = torch.tensor([size / 4, size / 4, 8.0, 8.0])
        det[4, 1] = 0.05
        self.register_buffer("det", det[None])

    def forward(self, x):
        red = x[:, 0:1] - 0.5 * (x[:, 1:2] + x[:, 2:3])             # [1, 1, S, S] in [-1, 1]
        proto = torch.nn.functional.avg_pool2d(red, 4) * 40.0 - 10.0  # > 0 on red pixels
        protos = torch.cat([proto, torch.zeros_like(proto).repeat(1, self.nm - 1, 1, 1)], 1)
        return self.det + 0.0 * x.mean(), protos


class TinyDepth(torch.nn.Module):
    """depth = 1 + 2 * (mean over RGB), metres; output [1, 1, H, W]."""

    def forward(self, x):
        return 1.0 + 2.0 * x.mean(1, keepdim=True)


class TinyEmbedder(torch.nn.Module):
    """[1, 3, S, S] -> [1, 6]: mean and standard deviation per channel (similar colours -> similar vectors)."""

    def forward(self, x):
        return torch.cat([x.mean((2, 3)), x.std((2, 3))], 1)


def export(model: torch.nn.Module, path: Path, shape: tuple[int, ...], outputs: list[str], dynamic: bool = False,
           metadata: dict[str, str] | None = None) -> Path:
    axes = {"images": {2: "h", 3: "w"}} if dynamic else None
    torch.onnx.export(model.eval(), torch.rand(*shape), str(path), input_names=["images"], output_names=outputs,
                      dynamic_axes=axes, dynamo=False, opset_version=17)
    if metadata:
        import onnx
        m = onnx.load(str(path))
        for k, v in metadata.items():
            entry = m.metadata_props.add()
            entry.key, entry.value = k, v
        onnx.save(m, str(path))
    return path
