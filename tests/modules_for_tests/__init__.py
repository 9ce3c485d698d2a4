"""Small module programs that integration tests start as separate processes."""
