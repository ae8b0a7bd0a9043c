"""A stage registry of the real ingest stage alone (econsg's own settings), so that each fuzz case
keys one stage instead of sixteen."""

from econsg import ALWAYS_LIBRARIES, FIRST_PARTY, FRAME_DIMS, NUMERICS, SECTION_ALIASES  # noqa: F401

STAGES_PACKAGE = "stages"
ORDER = ("ingest",)
COMMANDS = ()
