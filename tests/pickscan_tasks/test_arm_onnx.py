"""The ``onnx`` arm backend with a tiny model this test builds and exports itself."""

from __future__ import annotations

import numpy as np
import torch

from pickscan_tasks.arm import OnnxSegmenter


class RedIsArm(torch.nn.Module):
    """Logit = 20 * (red - 0.5): pixels with red above half are arm."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return 20.0 * (x[:, 0:1] - 0.5)


def test_onnx_backend_runs_a_user_model(tmp_path):
    path = tmp_path / "arm.onnx"
    torch.onnx.export(RedIsArm(), torch.zeros(1, 3, 8, 6), str(path), input_names=["rgb"], output_names=["logits"], dynamo=False)
    segmenter = OnnxSegmenter.load(path, threshold=0.5)
    rgb = np.zeros((2, 8, 6, 3), np.uint8)
    rgb[0, 2:4, 1:3, 0] = 255
    rgb[1, :, 5, 0] = 200
    masks = segmenter.segment(rgb, np.zeros((2, 8, 6), np.float32), start=0)
    assert masks.shape == (2, 8, 6)
    assert masks[0].sum() == 4 and masks[0, 2:4, 1:3].all()
    assert masks[1].sum() == 8 and masks[1, :, 5].all()
