"""Vision sensor: classification, blobs, features, tracer (SPEC section 3)."""
