"""Errors raised when a config, plan or calibration file is not what it must be."""

from __future__ import annotations


class ConfigError(ValueError):
    """A config file failed validation; the message names the file, the field path and the reason."""
