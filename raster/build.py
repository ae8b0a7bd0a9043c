"""`python -m raster.build`: compile the C++ rasteriser into build/raster_ext (used by make)."""

from __future__ import annotations

import sys
import time


def main() -> int:
    from raster import _ext

    start = time.perf_counter()
    try:
        _ext.build(verbose="-v" in sys.argv)
    except Exception as err:
        print(f"raster: building the C++ extension failed: {err}", file=sys.stderr)
        return 1
    print(f"raster: C++ extension ready in {_ext.BUILD_DIR} ({time.perf_counter() - start:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
