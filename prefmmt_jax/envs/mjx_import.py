"""``mujoco.mjx``, imported with its import-time prints kept off stdout.

MJX prints "Failed to import warp: ..." to stdout on every import when the optional warp-lang
package is absent, which breaks the CLIs' machine-readable output (``prefmmt-datasets`` prints
JSON). The text is kept in ``IMPORT_MESSAGES`` and shown only when the Warp backend is asked for.
"""
from __future__ import annotations

import contextlib
import io

_captured = io.StringIO()
with contextlib.redirect_stdout(_captured):
    from mujoco import mjx  # noqa: E402  (the import whose prints are captured)

IMPORT_MESSAGES = _captured.getvalue().strip()


def warp_available() -> bool:
    """True if MJX's Warp backend could be imported."""
    from mujoco.mjx import warp as mjx_warp
    return bool(getattr(mjx_warp, "WARP_INSTALLED", False))


__all__ = ["mjx", "IMPORT_MESSAGES", "warp_available"]
