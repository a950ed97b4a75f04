"""Demonstrations runnable from `novaplan demo`."""
