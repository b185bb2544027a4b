"""``.r3d`` frame entries encoded where they are rendered (in worker processes), written by one writer.

:func:`encode_frame` does exactly what :meth:`storage.record3d.Record3DWriter.add_frame` does to the image,
depth and confidence of a frame, and :meth:`EncodedRecord3DWriter.add_encoded_frame` appends the result
with the same bookkeeping, so ``add_encoded_frame(encode_frame(rgb, depth, conf, q), pose, t)`` writes the
same bytes as ``add_frame(rgb, depth, pose, t, conf)`` (a test holds the two together). Sending a frame
from a worker as its JPEG and LZFSE bytes costs about a twentieth of sending the raw image.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import liblzfse
import numpy as np

from storage.geometry import OPENGL_TO_OPENCV_CAMERA, quaternions_from_poses
from storage.record3d import Record3DWriter


@dataclass
class EncodedFrame:
    """One frame's archive entries: ``rgbd/i.jpg``, ``rgbd/i.depth`` and (optional) ``rgbd/i.conf`` bytes."""

    jpg: bytes
    depth: bytes
    conf: bytes | None
    rgb_shape: tuple[int, ...]
    depth_shape: tuple[int, ...]


def encode_frame(rgb: np.ndarray, depth: np.ndarray, confidence: np.ndarray | None, jpeg_quality: int) -> EncodedFrame:
    """Encode a frame as :meth:`Record3DWriter.add_frame` does: RGB (h,w,3) uint8 -> JPEG, depth -> LZFSE float32."""
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    conf = None if confidence is None else liblzfse.compress(np.ascontiguousarray(confidence, dtype=np.uint8).tobytes())
    return EncodedFrame(jpg.tobytes(), liblzfse.compress(np.ascontiguousarray(depth, dtype="<f4").tobytes()), conf, tuple(rgb.shape), tuple(depth.shape))


class EncodedRecord3DWriter(Record3DWriter):
    """A :class:`Record3DWriter` that also appends frames already encoded by :func:`encode_frame`."""

    def add_encoded_frame(self, frame: EncodedFrame, pose_cv: np.ndarray, timestamp: float) -> None:
        """Append one encoded frame with its camera-to-world pose (OpenCV camera axes) and timestamp (s)."""
        i = len(self._poses)
        w, h = self.rgb_size
        dw, dh = self.depth_size
        if frame.rgb_shape != (h, w, 3) or frame.depth_shape != (dh, dw):
            raise ValueError(f"frame {i}: rgb {frame.rgb_shape} / depth {frame.depth_shape} do not match {(h, w, 3)} / {(dh, dw)}")
        self._write(f"rgbd/{i}.jpg", frame.jpg)
        self._write(f"rgbd/{i}.depth", frame.depth)
        if frame.conf is not None:
            self._write(f"rgbd/{i}.conf", frame.conf)
        quat, trans = quaternions_from_poses(np.asarray(pose_cv) @ OPENGL_TO_OPENCV_CAMERA)
        self._poses.append([*quat[0].tolist(), *trans[0].tolist()])
        self._stamps.append(float(timestamp))
