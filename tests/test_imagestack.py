import numpy as np
import pytest

from nacr_core.imagestack import ImageStack


def test_stack_round_trips_images_of_two_sizes_and_leaves_no_file(tmp_path):
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, s, dtype=np.uint8) for s in ((5, 7, 3), (4, 9, 3), (5, 7, 3))]
    stack = ImageStack.write(iter(imgs), tmp_path)
    assert len(stack) == 3 and list(tmp_path.iterdir()) == []  # mapped, then unlinked
    for a, b in zip(imgs, stack, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(stack[-1], imgs[2])
    assert [im.shape for im in stack[1:]] == [(4, 9, 3), (5, 7, 3)]
    np.testing.assert_array_equal(stack.pixels, np.concatenate([im.reshape(-1, 3) for im in imgs]))
    assert list(stack.starts) == [0, 35, 71, 106]
    with pytest.raises(ValueError):  # mapped read-only: nothing writes the images back
        stack[0][0, 0, 0] = 1
    with pytest.raises(IndexError):
        stack[3]


def test_stack_of_nothing_and_a_bad_image(tmp_path):
    assert len(ImageStack.write([], tmp_path)) == 0
    with pytest.raises(ValueError, match="RGB uint8"):
        ImageStack.write([np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.uint8)], tmp_path)
    assert list(tmp_path.iterdir()) == []  # the half-written file is gone too
