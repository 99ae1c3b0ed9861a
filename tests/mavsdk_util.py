"""Helpers for the MAVSDK 4 tests."""

from __future__ import annotations

import asyncio


async def first(gen, cond=lambda _: True, timeout_s: float = 60.0):
    """The first item of an async telemetry stream that satisfies ``cond`` (None if the stream ends)."""

    async def run():
        async for item in gen:
            if cond(item):
                return item
        return None

    return await asyncio.wait_for(run(), timeout_s)
