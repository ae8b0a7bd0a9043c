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


# ---- a diamond: ingest -> (left, right) -> join, for stages that run side by side -----------

DIAMOND_INIT = '''
ORDER = ("ingest", "left", "right", "join")
COMMANDS = ()
SECTION_ALIASES = {"scene": "ingest"}
'''

DIAMOND_INGEST = '''
"""A number."""
from dataclasses import dataclass
import numpy as np
from pipeline.stage import Outputs

VERSION = 1
INPUTS = ()


@dataclass(frozen=True)
class Params:
    n: int = 3
    """The number."""


def run(params, inputs, ctx):
    out = Outputs()
    out.add("values", np.arange(params.n, dtype=np.float64), ("item",))
    return out
'''

# left and right each say they started, then wait (up to `wait_s`) until the other has: run one
# at a time they cannot both pass, run side by side they both do
DIAMOND_SIDE = '''
"""One side."""
from dataclasses import dataclass
import threading
import time
import numpy as np
from pipeline.stage import Outputs, StageError

VERSION = 1
INPUTS = ("ingest",)
SIDE, OTHER = {side!r}, {other!r}
EVENTS = __import__("builtins").__dict__.setdefault("_toy_diamond_events", {{}})


@dataclass(frozen=True)
class Params:
    wait_s: float = 0.0
    """Wait this long for the other side to start (0: do not wait)."""
    fail: bool = False
    """Raise a StageError after the wait."""
    steps: int = 0
    """Then iterate this many 0.05 s progress steps (to test interruption)."""


def run(params, inputs, ctx):
    EVENTS.setdefault(SIDE, threading.Event()).set()
    if params.wait_s and not EVENTS.setdefault(OTHER, threading.Event()).wait(params.wait_s):
        raise StageError(f"{{SIDE}}: {{OTHER}} did not start within {{params.wait_s}} s")
    if params.fail:
        raise StageError(f"{{SIDE}}.fail: asked to fail")
    for _ in ctx.progress(range(params.steps), total=params.steps, desc="steps"):
        time.sleep(0.05)
    out = Outputs()
    out.add("values", inputs["ingest"].np("values") * (2 if SIDE == "left" else 3), ("item",))
    return out
'''

DIAMOND_JOIN = '''
"""Both sides, or the left alone."""
from dataclasses import dataclass
import numpy as np
from pipeline.stage import Outputs

VERSION = 1
INPUTS = ("left", "right")


@dataclass(frozen=True)
class Params:
    use_right: bool = True
    """Read the right side too."""


def inputs_for(params):
    return INPUTS if params.use_right else ("left",)


def run(params, inputs, ctx):
    v = inputs["left"].np("values")
    if params.use_right:
        v = v + inputs["right"].np("values")
    out = Outputs()
    out.add("values", v, ("item",))
    return out
'''


def make_diamond(root: Path) -> str:
    import builtins

    builtins.__dict__.pop("_toy_diamond_events", None)  # a fresh pair of "started" events
    name = f"toydiamond_{next(_counter)}"
    pkg = root / name
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(DIAMOND_INIT)
    (pkg / "ingest.py").write_text(DIAMOND_INGEST)
    (pkg / "left.py").write_text(DIAMOND_SIDE.format(side="left", other="right"))
    (pkg / "right.py").write_text(DIAMOND_SIDE.format(side="right", other="left"))
    (pkg / "join.py").write_text(DIAMOND_JOIN)
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    return name
