"""tca hero."""
