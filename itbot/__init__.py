"""Composition root: the `itbot` command, the offline simulator and the paper reproduction."""
