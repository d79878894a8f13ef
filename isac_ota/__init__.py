"""Shared package: the math, the wire protocol and the configuration. Depends on no process package."""
