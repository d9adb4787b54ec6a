"""Streaming statistics for the nodes' diagnostics."""

from __future__ import annotations


def percentiles(name: str, xs: list[float]) -> dict[str, float]:
    """p50/p99/max of the last 5,000 samples, as ``name.p50`` ... (for diag stats)."""
    if not xs:
        return {}
    s = sorted(xs[-5000:])
    pick = lambda q: s[min(len(s) - 1, int(q * (len(s) - 1) + 0.5))]  # noqa: E731
    return {f"{name}.p50": pick(0.5), f"{name}.p99": pick(0.99), f"{name}.max": s[-1],
            f"{name}.n": float(len(xs))}
