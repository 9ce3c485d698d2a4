"""tca modules: the format language, the wire protocol and the Python module SDK."""
