"""Ball-trajectory estimators and impact predictors (SPEC section 4)."""
