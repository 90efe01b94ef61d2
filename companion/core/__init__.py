"""The pure brain: estimation, control, safety, release and the flight core. No I/O, no asyncio, no clock."""
