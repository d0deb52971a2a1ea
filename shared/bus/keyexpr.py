"""Key-expression intersection with zenoh's wildcard rules (``*`` one chunk, ``**`` any number)."""

from __future__ import annotations

from functools import lru_cache


def intersects(a: str, b: str) -> bool:
    """True if some concrete key matches both ``a`` and ``b`` (either may hold wildcards)."""
    return _match(tuple(a.split("/")), tuple(b.split("/")))


@lru_cache(maxsize=4096)
def _match(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a and not b:
        return True
    if a and a[0] == "**":
        return _match(a[1:], b) or (bool(b) and _match(a, b[1:]))
    if b and b[0] == "**":
        return _match(a, b[1:]) or (bool(a) and _match(a[1:], b))
    if not a or not b:
        return False
    head_ok = a[0] == b[0] or a[0] == "*" or b[0] == "*"
    return head_ok and _match(a[1:], b[1:])
