"""What every command group shares: the one-line-error parser, the bounded number types."""

from __future__ import annotations

import argparse
import math
import sys


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like argparse but without the usage dump
        self.exit(2, f"{self.prog}: error: {message}\n")


def fail(msg: str, code: int = 2):
    print(f"taljax: error: {msg}", file=sys.stderr)
    return code


def number(cast, low, inclusive: bool, high=None):
    """argparse type: ``cast`` the text and require it above (or at) ``low``, finite, and at
    most ``high`` (a bound on what one run can hold: counts that would exhaust memory)."""
    kind = "an integer" if cast is int else "a number"
    bound = f">= {low}" if inclusive else ("positive" if low == 0 else f"> {low}")
    if high is not None:
        bound = f"in [{low}, {high}]" if inclusive else f"in ({low}, {high}]"

    def parse(v: str):
        try:
            x = cast(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {kind}: {v!r}") from None
        if not (math.isfinite(x) and (x >= low if inclusive else x > low) and (high is None or x <= high)):
            raise argparse.ArgumentTypeError(f"must be {bound}, got {v}")
        return x

    return parse


# Seeds reach numpy's generators and jax.random.PRNGKey: 32 bits fit both everywhere
# (a course's layout is seed + trial, checked against the same bound).
MAX_SEED = 2**32 - 1
positive = number(float, 0, inclusive=False)
seed = number(int, 0, inclusive=True, high=MAX_SEED)
jobs = number(int, 1, inclusive=True, high=1024)
count = number(int, 1, inclusive=True)                         # epochs, steps, batches: bounded by time only
port = number(int, 1, inclusive=True, high=65535)
minutes = number(float, 0, inclusive=False, high=6000.0)       # 100 h of driving in one command
rate = number(float, 0, inclusive=False, high=1000.0)          # Hz: no robot logs odometry faster
cells = number(int, 1, inclusive=True, high=4096)
seconds = number(float, 0, inclusive=False, high=86400.0)
