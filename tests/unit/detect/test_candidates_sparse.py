"""Both ways of labelling (OpenCV on the occupied lines of a sparse mask; runs joined row to row on a
dense one) give exactly OpenCV's labelling of the whole mask: the same blobs, statistics, centroids and
order (``cv2.connectedComponentsWithStats`` is the judge, on its own threads for large masks)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from wamival.detect.candidates import _label_runs, connected_components

LABELLERS = [connected_components, _label_runs]


def _full(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
    return stats[1:n], centroids[1:n]


def _sparse_mask(rng: np.random.Generator, h: int, w: int, blobs: int) -> np.ndarray:
    mask = np.zeros((h, w), np.uint8)
    for _ in range(blobs):
        bh, bw = rng.integers(1, 9, 2)
        y, x = rng.integers(0, h - bh + 1), rng.integers(0, w - bw + 1)
        mask[y:y + bh, x:x + bw] = rng.random((bh, bw)) < 0.7  # ragged blobs, some split, some diagonal
    return mask


@pytest.mark.parametrize("label", LABELLERS)
@pytest.mark.parametrize("seed", range(12))
def test_sparse_masks_give_the_same_blobs_order_and_statistics(seed: int, label) -> None:
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(200, 700)), int(rng.integers(200, 700))
    mask = _sparse_mask(rng, h, w, int(rng.integers(1, 60)))
    want_stats, want_centroids = _full(mask)
    stats, centroids = label(mask)
    np.testing.assert_array_equal(stats, want_stats)
    np.testing.assert_array_equal(centroids, want_centroids)


@pytest.mark.parametrize("label", LABELLERS)
def test_blobs_on_the_frame_edges_and_one_line_apart(label) -> None:
    mask = np.zeros((300, 400), np.uint8)
    mask[0, 0] = mask[299, 399] = mask[0, 399] = mask[299, 0] = 1
    mask[100:103, 50:53] = 1
    mask[104:106, 50:53] = 1  # one empty row between: two blobs
    mask[106, 53] = 1  # diagonal neighbour of the second: the same blob
    mask[200, 200:204] = mask[201, 204] = 1  # diagonal across a column step
    for got, want in zip(label(mask), _full(mask), strict=True):
        np.testing.assert_array_equal(got, want)
    assert len(label(mask)[0]) == 7


@pytest.mark.parametrize("label", LABELLERS)
@pytest.mark.parametrize("fill", [0.0, 0.5])
def test_empty_and_dense_masks(fill: float, label) -> None:
    mask = (np.random.default_rng(3).random((120, 130)) < fill).astype(np.uint8)
    for got, want in zip(label(mask), _full(mask), strict=True):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("label", LABELLERS)
@pytest.mark.parametrize("seed", range(40))
def test_random_masks_of_any_density_and_shape(seed: int, label) -> None:
    """Noise of 2 % to 70 % (some dilated into touching shapes), frames down to one row or column."""
    rng = np.random.default_rng(1000 + seed)
    h, w = int(rng.integers(1, 90)), int(rng.integers(1, 110))
    mask = (rng.random((h, w)) < rng.choice([0.02, 0.1, 0.3, 0.5, 0.7])).astype(np.uint8)
    if seed % 3 == 0:
        mask = cv2.dilate(mask, np.ones((2, 2), np.uint8))
    mask[mask > 0] = rng.integers(1, 256)  # any nonzero value is foreground
    for got, want in zip(label(mask), _full(mask), strict=True):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("shape", [(2048, 2048), (1537, 2301)])
def test_large_masks_against_opencvs_parallel_labelling(shape: tuple[int, int]) -> None:
    """Thousands of blobs on a frame large enough for OpenCV to label it in stripes on its threads."""
    rng = np.random.default_rng(shape[1])
    mask = cv2.dilate((rng.random(shape) < 0.004).astype(np.uint8), np.ones((3, 3), np.uint8))
    threads = cv2.getNumThreads()
    cv2.setNumThreads(2)
    try:
        want = _full(mask)
    finally:
        cv2.setNumThreads(threads)
    got = connected_components(mask)
    assert len(want[0]) > 5000
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
