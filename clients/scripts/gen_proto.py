"""Regenerate the checked-in protobuf module: ``python clients/scripts/gen_proto.py``.

Runs ``hotgp/_gen.py`` by path, so it works before the package imports (e.g. when the
generated module is missing or stale).
"""

from __future__ import annotations

import runpy
from pathlib import Path

if __name__ == "__main__":
    runpy.run_path(
        str(Path(__file__).resolve().parent.parent / "hotgp" / "_gen.py"), run_name="__main__"
    )
