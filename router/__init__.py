"""tca router."""
