"""A toy stage package written into tmp_path, so tests can edit stage sources freely."""

import itertools
import sys
import textwrap
from pathlib import Path

_counter = itertools.count()

INIT = '''
ORDER = ("ingest", "double", "total", "later")
COMMANDS = ()
SECTION_ALIASES = {"scene": "ingest"}
FRAME_DIMS = ("view",)
'''

SOURCE = '''
"""Make numbers."""
from dataclasses import dataclass, field
import numpy as np
from pipeline.stage import Outputs, StageError

VERSION = 1
INPUTS = ()


@dataclass(frozen=True)
class Params:
    n: int = 4
    """How many numbers."""
    scale: float = 1.0
    """Multiply by this."""
    path: str = field(default="", metadata={"key": False})
    """A data file (content enters the key, the path does not)."""
    fail: bool = False
    """Raise a StageError."""


def raw_inputs(params):
    return [params.path] if params.path else []


def run(params, inputs, ctx):
    if params.fail:
        raise StageError("scene.fail: asked to fail")
    out = Outputs()
    extra = 0.0
    if params.path:
        extra = float(open(params.path).read().strip() or 0)
    out.add("values", np.arange(params.n, dtype=np.float32) * params.scale + extra, ("item",))
    out.add("names", np.array(["a", "bb", "ccc"]), ("name",))
    out.attrs["total_in"] = float(params.n)
    return out
'''

DOUBLE = '''
"""Double them."""
from dataclasses import dataclass
import numpy as np
from pipeline.stage import Outputs

VERSION = 1
INPUTS = ("ingest",)


@dataclass(frozen=True)
class Params:
    factor: float = 2.0
    """The factor."""


def run(params, inputs, ctx):
    v = inputs["ingest"].np("values")
    out = Outputs()
    frames = [np.full((2, 3), x * params.factor, np.float32) for x in v]
    out.stream("frames", (len(v), 2, 3), np.float32, ("view", "y", "x"),
               ctx.progress(iter(frames), total=len(v), desc="frames"))
    return out
'''

TOTAL = '''
"""Sum them."""
from dataclasses import dataclass
import json
import os
import time
import numpy as np
from pipeline.stage import Outputs

VERSION = 1
INPUTS = ("double",)


@dataclass(frozen=True)
class Params:
    sleep_s: float = 0.0
    """Sleep this long (to test interruption)."""


def run(params, inputs, ctx):
    frames = inputs["double"]["frames"]
    total = float(np.asarray(frames[:]).sum())
    marker = os.environ.get("TOY_MARKER")
    if marker:
        open(marker, "w").write("started")
    time.sleep(params.sleep_s)
    out = Outputs()
    out.add("total", np.array([total]), ("one",))
    out.attrs["total"] = total
    out.files["metrics.json"] = json.dumps({"total": total}).encode()
    return out
'''


def make_package(root: Path) -> str:
    name = f"toystages_{next(_counter)}"
    pkg = root / name
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(INIT)
    (pkg / "ingest.py").write_text(textwrap.dedent(SOURCE))
    (pkg / "double.py").write_text(textwrap.dedent(DOUBLE))
    (pkg / "total.py").write_text(textwrap.dedent(TOTAL))
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    return name
