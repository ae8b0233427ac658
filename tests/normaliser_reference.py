"""A running normaliser checked against NumPy's weighted statistics of the rows it should hold."""

import numpy as np

from hid_jax.continuous import Normalizer, normalizer_std


def assert_normaliser_fits(norm: Normalizer, rows, weights) -> None:
    """``norm`` holds ``rows`` (N, D), row i counted ``weights[i]`` times: mean, std and count."""
    rows, weights = np.asarray(rows, np.float64), np.asarray(weights, np.float64)
    mean = np.average(rows, axis=0, weights=weights)
    std = np.sqrt(np.average((rows - mean) ** 2, axis=0, weights=weights))
    np.testing.assert_allclose(norm.mean, mean, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(normalizer_std(norm, 1e-8), std, rtol=1e-4)
    np.testing.assert_allclose(float(norm.count), weights.sum(), rtol=1e-5)
