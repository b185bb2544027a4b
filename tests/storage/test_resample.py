"""Area shrinking against OpenCV's INTER_AREA, and its taps by hand."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from storage.resample import area_taps, shrink_area


def test_area_taps_by_hand():
    # 5 -> 2: cells of 2.5 pixels, [0, 2.5) and [2.5, 5); the middle pixel is split in halves
    index, weight = area_taps(5, 2)
    assert index.tolist() == [[0, 1, 2], [2, 3, 4]]
    np.testing.assert_allclose(weight, [[0.4, 0.4, 0.2], [0.2, 0.4, 0.4]], rtol=1e-6)
    # 4 -> 4: every pixel itself
    index, weight = area_taps(4, 4)
    assert index[:, 0].tolist() == [0, 1, 2, 3] and weight[:, 0].tolist() == [1, 1, 1, 1]
    with pytest.raises(ValueError):
        area_taps(3, 4)


@pytest.mark.parametrize(
    "src, dst",
    [((360, 480), (192, 256)), ((720, 960), (192, 256)), ((300, 200), (77, 61)), ((400, 300), (200, 170)), ((97, 89), (96, 88)), ((64, 48), (63, 48))],
)
@pytest.mark.parametrize("channels", [1, 3])
def test_shrink_area_equals_opencv_to_the_bit(src, dst, channels):
    rng = np.random.default_rng(src[0] * 7 + dst[1] + channels)
    shape = (src[1], src[0]) + ((channels,) if channels > 1 else ())
    image = rng.integers(0, 256, shape, dtype=np.uint8)
    image[: src[1] // 3] = 255  # saturated rows: rounding at the top of the range
    expected = cv2.resize(image, dst, interpolation=cv2.INTER_AREA)
    got = shrink_area(image, dst)
    assert got.shape == expected.shape and got.dtype == np.uint8
    np.testing.assert_array_equal(got, expected)


def test_shrink_area_integer_factors_and_bad_sizes():
    image = np.arange(4 * 6, dtype=np.uint8).reshape(4, 6)
    np.testing.assert_array_equal(shrink_area(image, (3, 2)), cv2.resize(image, (3, 2), interpolation=cv2.INTER_AREA))
    # hand-computed: the mean of each 2x2 block of the ramp, rounded (values 0..23, rows of 6)
    assert shrink_area(image, (3, 2)).tolist() == [[4, 6, 8], [16, 18, 20]]
    with pytest.raises(ValueError):
        shrink_area(image, (7, 2))
    with pytest.raises(ValueError):
        shrink_area(image.astype(np.float32), (3, 2))
