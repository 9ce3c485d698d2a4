"""tca tools."""
