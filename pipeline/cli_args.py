"""Command-line argument types shared by ``contactgrasp`` and ``contactgrasp eval``."""

from __future__ import annotations

from typing import Annotated

import tyro

SetOverrides = Annotated[tuple[tuple[str, ...], ...], tyro.conf.UseAppendAction]
"""``--set SECTION.FIELD=VALUE ...``, repeatable: ``--set a=1 --set b=2`` and ``--set a=1 b=2``
both apply a and b (a plain tuple field would keep only the last ``--set`` of several)."""


def set_items(groups: tuple[tuple[str, ...], ...]) -> list[str]:
    """The ``SECTION.FIELD=VALUE`` strings of every ``--set``, in command-line order."""
    return [item for group in groups for item in group]
