"""Progress bars for the long, silent parts of a command: tqdm on stderr, shown only once a step has run
for ``BAR_DELAY_S`` (a small set or a test draws none), redrawn at most every 5 s (logs stay short)."""

from __future__ import annotations

BAR_DELAY_S = 2.0  # s; steps shorter than this draw no bar


def bar(iterable=None, desc: str = "", enabled: bool = True, **kwargs):
    """``tqdm(iterable)`` named ``desc``, cleared when done; ``enabled=False`` draws nothing."""
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, disable=not enabled, leave=False, mininterval=5.0, delay=BAR_DELAY_S, **kwargs)
