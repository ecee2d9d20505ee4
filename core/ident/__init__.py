"""Frequency-response identification (SPEC section 7)."""
