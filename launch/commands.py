"""Subcommands beyond ``sim``: the emulator's processes, recording and analysis."""

from __future__ import annotations

import argparse


def add_subcommands(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Register the subcommands on the ``swarm`` parser."""
