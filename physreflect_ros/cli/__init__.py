"""The `physreflect` command."""
