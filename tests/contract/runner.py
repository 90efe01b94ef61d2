"""How a contract check meets its rig: each check runs in a fresh event loop against a rig built
by the implementation's *rig factory* (a zero-argument callable returning an async context
manager that yields the rig, started, and tears it all down afterwards)."""

from __future__ import annotations

import asyncio
from contextlib import AbstractAsyncContextManager
from typing import Awaitable, Callable, TypeVar

Rig = TypeVar("Rig")


def run_check(check: Callable[[Rig], Awaitable[None]], factory: Callable[[], AbstractAsyncContextManager[Rig]]) -> None:
    async def main() -> None:
        async with factory() as rig:
            await check(rig)

    asyncio.run(main())
