"""argparse value types the commands share: argparse then names the flag in its refusal
(``argument --seed: invalid seed value: '-1' ...``, exit 2), as for any other bad value."""

from __future__ import annotations

import argparse
import math


def seed(text: str) -> int:
    """A random seed: a non-negative integer (numpy refuses negative ones)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: a seed is a non-negative integer")
    return v


def positive_m(text: str) -> float:
    """A length in metres: finite and positive."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: a length is a positive finite number "
                                         "of metres")
    return v


def noise_sigma_m(text: str) -> float:
    """The identification's white-noise sigma: the page's and the experiment's bounds
    (0, 0.1] m."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 < v <= 0.1:
        raise argparse.ArgumentTypeError(f"{text!r}: the white-noise sigma is 0 < sigma <= "
                                         "0.1 m (more drives the robot into its limits)")
    return v
