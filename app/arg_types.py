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
