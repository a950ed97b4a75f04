"""Small input checks shared by the grounding modules.

Each check raises GroundingError naming the field, so a malformed request
fails where it enters the geometry instead of as a NaN somewhere downstream.
"""

import numpy as np

from novaplan_drake.grounding.errors import GroundingError


def as_float_array(value, name: str) -> np.ndarray:
    """`value` as a float64 array, or a GroundingError naming `name`."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise GroundingError(
            f"{name} must be numeric, got {type(value).__name__}: {error}")
    return array


def require_shape(array: np.ndarray, name: str, shape: tuple) -> None:
    """Checks `array.shape` against `shape`, where None matches any size."""
    matches = (array.ndim == len(shape) and all(
        expected is None or actual == expected
        for actual, expected in zip(array.shape, shape)))
    if not matches:
        wanted = "x".join("N" if size is None else str(size)
                          for size in shape)
        raise GroundingError(
            f"{name} must have shape {wanted}, got {array.shape}")


def require_nonempty(array: np.ndarray, name: str) -> None:
    if array.size == 0:
        raise GroundingError(f"{name} is empty (shape {array.shape})")


def require_finite(array: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(array)):
        count = int(np.count_nonzero(~np.isfinite(array)))
        raise GroundingError(
            f"{name} has {count} non-finite values (NaN or inf)")


def require_same_length(first: np.ndarray, first_name: str,
                        second: np.ndarray, second_name: str) -> None:
    if first.shape[0] != second.shape[0]:
        raise GroundingError(
            f"{first_name} has {first.shape[0]} entries but {second_name} "
            f"has {second.shape[0]}")


def make_rng(rng) -> np.random.Generator:
    """A Generator from a seed, an existing Generator, or None (seed 0).

    None maps to seed 0, not to fresh entropy: the grounding stage promises
    the same answer for the same input (NovaPlan's RANSAC seed is also 0).
    """
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng(0 if rng is None else rng)
