"""Errors of the network layer that the command line reports in one line (exit status 2);
here, without Zenoh, so that importing them costs nothing."""

from __future__ import annotations

__all__ = ["HubRefused", "ZenohConfigError"]


class HubRefused(ConnectionError):
    """The hub cannot be reached or refuses this process (one line: why)."""


class ZenohConfigError(ValueError):
    """A user's Zenoh settings (``--zenoh-config``) that Zenoh does not accept (one line)."""
