"""Built-in plugins of mpmlctl, registered through the same entry points as third-party ones."""
