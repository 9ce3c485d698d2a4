"""The exit codes of every `tca` command, in one place (issue #18).

Every command returns one of these; `tca --help` prints :data:`EPILOG`, and the tests
(tests/test_cli_contract.py) check the named cases. Kept free of imports so that any
module (and `tca --help`) can read it without starting anything.
"""
from __future__ import annotations

import re

__all__ = ["EXIT_OK", "EXIT_FAIL", "EXIT_USAGE", "EXIT_UNREACHABLE", "EXIT_NOT_FOUND", "EXIT_INTERNAL",
           "EXIT_INTERRUPTED", "TABLE", "EPILOG", "strip_source", "UsageError"]

EXIT_OK = 0           #: done
EXIT_FAIL = 1         #: refused or failed: a blackboard rejection, an error reply, a node in the wrong state
EXIT_USAGE = 2        #: bad usage: bad arguments, bad JSON, a bad expression or pattern, a bad file
EXIT_UNREACHABLE = 3  #: central cannot be reached
EXIT_NOT_FOUND = 4    #: no such key, constraint, node, message or file
EXIT_INTERNAL = 5     #: a bug in tca (an unexpected exception); please report it
EXIT_INTERRUPTED = 130  #: Ctrl-C

TABLE: tuple[tuple[int, str], ...] = (
    (EXIT_OK, "ok"),
    (EXIT_FAIL, "refused or failed"),
    (EXIT_USAGE, "bad usage (arguments, JSON, expressions)"),
    (EXIT_UNREACHABLE, "central unreachable"),
    (EXIT_NOT_FOUND, "not found"),
    (EXIT_INTERNAL, "internal error (please report)"),
    (EXIT_INTERRUPTED, "interrupted"),
)

EPILOG = "Exit codes: " + ", ".join(f"{code} {what}" for code, what in TABLE) + "."

class UsageError(Exception):
    """Bad usage found after parsing (exit 2), e.g. a malformed $TCA_CENTRAL; the text says
    what is wrong and what to do. Here, not in tools/cli.py: `python -m tca.tools.cli` runs that
    file as __main__, a second copy whose classes would not match."""


# zenoh's errors end in the Rust source line that raised them:
# "... at /root/.cargo/git/checkouts/zenoh-0a1b/4c5d/zenoh/src/net/runtime/orchestrator.rs:447."
_SOURCE = re.compile(r"\s+at\s+/[^\s\]\)\}\"']+?\.rs:\d+(?::\d+)?\.?(?=[\s\]\)\}\"',;]|$)")


def strip_source(text: str) -> str:
    """``text`` without zenoh's ``at /....rs:NNN.`` source-path suffixes (meaningless to a user)."""
    return _SOURCE.sub("", text)
