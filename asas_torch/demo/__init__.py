"""``asas demo``: the whole system on the embedded synthetic default, as
typed steps (:mod:`.steps`) sharing a :class:`DemoContext`.

Example:
    >>> from asas_torch.config import Config
    >>> from asas_torch.demo import run_demo
    >>> ctx = run_demo("asas_demo", Config(), quick=True)  # doctest: +SKIP
    >>> ctx.results.drive_report  # doctest: +SKIP
"""

from __future__ import annotations

import time
from pathlib import Path

from .context import DemoContext, DemoResults

__all__ = ["DemoContext", "DemoResults", "run_demo"]


def run_demo(out: str | Path, config, seed: int = 0, quick: bool = False, echo=print) -> DemoContext:
    """Run every step of :data:`~asas_torch.demo.steps.STEPS` into ``out``."""
    from .steps import STEPS

    ctx = DemoContext(out=Path(out), config=config, seed=seed, quick=quick)
    ctx.out.mkdir(parents=True, exist_ok=True)
    for step in STEPS:
        t = time.perf_counter()
        step(ctx)
        echo(f"  [{step.__name__}] {time.perf_counter() - t:.1f}s")
    return ctx
