"""tca rover."""
