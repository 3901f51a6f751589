"""Small utilities shared by the commands."""
