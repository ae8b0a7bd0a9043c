"""A toy stage package with two independent branches, for the executor and object-store tests.

    ingest ─► left ──┐
       └────► right ─┴─► join

Every computation of a stage appends a file to $DTOY_COUNT_DIR (stage, key-ish params, start and
end times, pid), so tests can count computations and see overlap. `right` writes its pid to
$DTOY_COUNT_DIR/right.pid before sleeping, so a test can kill its worker in the middle of it.
"""

import itertools
import sys
import textwrap
from pathlib import Path

_counter = itertools.count()

INIT = '''
ORDER = ("ingest", "left", "right", "join")
COMMANDS = ()
SECTION_ALIASES = {"scene": "ingest"}
FRAME_DIMS = ("view",)
'''

COMMON = '''
import json
import os
import time
import uuid


def record(stage, t0, **extra):
    d = os.environ.get("DTOY_COUNT_DIR")
    if d:
        info = {"stage": stage, "start": t0, "end": time.time(), "pid": os.getpid(), **extra}
        with open(os.path.join(d, f"{stage}-{uuid.uuid4().hex}.json"), "w") as f:
            json.dump(info, f)


def busy(seconds):
    """CPU work (not a sleep), for the speed-up benchmark."""
    end = time.process_time() + seconds
    x = 0
    while time.process_time() < end:
        x += 1
    return x
'''

INGEST = '''
"""Make numbers."""
import time
from dataclasses import dataclass
import numpy as np
from pipeline.stage import Outputs
from ._common import record

VERSION = 1
INPUTS = ()


@dataclass(frozen=True)
class Params:
    n: int = 5
    """How many numbers."""
    offset: float = 0.0
    """Added to each."""


def run(params, inputs, ctx):
    t0 = time.time()
    out = Outputs()
    out.add("values", np.arange(params.n, dtype=np.float32) + params.offset, ("item",))
    record("ingest", t0, n=params.n)
    return out
'''

LEFT = '''
"""Double them, slowly."""
import time
from dataclasses import dataclass
import numpy as np
from pipeline.stage import Outputs
from ._common import busy, record

VERSION = 1
INPUTS = ("ingest",)


@dataclass(frozen=True)
class Params:
    sleep_s: float = 0.0
    """Sleep this long."""
    cpu_s: float = 0.0
    """Burn this much CPU."""


def run(params, inputs, ctx):
    t0 = time.time()
    v = inputs["ingest"].np("values")
    time.sleep(params.sleep_s)
    busy(params.cpu_s)
    out = Outputs()
    frames = [np.full((2, 3), x * 2, np.float32) for x in v]
    out.stream("frames", (len(v), 2, 3), np.float32, ("view", "y", "x"),
               ctx.progress(iter(frames), total=len(v), desc="frames"))
    record("left", t0)
    return out
'''

RIGHT = '''
"""Add one, slowly; can die on request."""
import os
import signal
import time
from dataclasses import dataclass
import numpy as np
from pipeline.stage import Outputs
from ._common import busy, record

VERSION = 1
INPUTS = ("ingest",)


@dataclass(frozen=True)
class Params:
    sleep_s: float = 0.0
    """Sleep this long."""
    cpu_s: float = 0.0
    """Burn this much CPU."""
    die: bool = False
    """Kill the process running this stage (a worker that dies every time)."""


def run(params, inputs, ctx):
    t0 = time.time()
    d = os.environ.get("DTOY_COUNT_DIR")
    if d:
        with open(os.path.join(d, "right.pid"), "w") as f:
            f.write(str(os.getpid()))
    if params.die:
        os.kill(os.getpid(), signal.SIGKILL)
    v = inputs["ingest"].np("values")
    time.sleep(params.sleep_s)
    busy(params.cpu_s)
    out = Outputs()
    out.add("plus", v + 1, ("item",))
    record("right", t0)
    return out
'''

JOIN = '''
"""Sum both branches."""
import json
import time
from dataclasses import dataclass
import numpy as np
from pipeline.stage import Outputs, StageError
from ._common import busy, record

VERSION = 1
INPUTS = ("left", "right")


@dataclass(frozen=True)
class Params:
    fail: bool = False
    """Raise a StageError."""
    cpu_s: float = 0.0
    """Burn this much CPU."""


def run(params, inputs, ctx):
    t0 = time.time()
    if params.fail:
        raise StageError("join.fail: asked to fail")
    busy(params.cpu_s)
    total = float(np.asarray(inputs["left"]["frames"][:]).sum() + inputs["right"].np("plus").sum())
    ctx.log(f"total {total}")
    out = Outputs()
    out.add("total", np.array([total]), ("one",))
    out.attrs["total"] = total
    out.files["metrics.json"] = json.dumps({"total": total}).encode()
    record("join", t0)
    return out
'''


def make_package(root: Path) -> str:
    name = f"dtoy_{next(_counter)}"
    pkg = root / name
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(INIT)
    (pkg / "_common.py").write_text(textwrap.dedent(COMMON))
    for stage, src in (("ingest", INGEST), ("left", LEFT), ("right", RIGHT), ("join", JOIN)):
        (pkg / f"{stage}.py").write_text(textwrap.dedent(src))
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    return name
