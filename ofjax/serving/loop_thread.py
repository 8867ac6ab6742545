"""An asyncio event loop on its own daemon thread, driven from synchronous code.

The VLM queue and the test chat server both serve blocking callers (the episode loop, pytest)
from asyncio code; each owns one of these.
"""
from __future__ import annotations

import asyncio
import threading


class LoopThread:
    """Starts a new event loop running forever on a daemon thread named ``name``."""

    def __init__(self, name: str = "asyncio-loop"):
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name=name, daemon=True)
        self._thread.start()

    def submit(self, coro):
        """Schedules ``coro`` on the loop; returns its concurrent.futures.Future."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    def run(self, coro):
        """Runs ``coro`` on the loop and blocks until it returns (its exception is raised)."""
        return self.submit(coro).result()

    def call_soon(self, fn, *args) -> None:
        """``fn(*args)`` on the loop's thread, from any thread."""
        self.loop.call_soon_threadsafe(fn, *args)

    def stop(self, timeout: float = 5.0) -> None:
        """Stops the loop, joins the thread (at most ``timeout`` s) and closes the loop."""
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=timeout)
        self.loop.close()
