"""``python -m hybridfluid.replay SESSION ...``: the same as ``hybridfluid replay``."""

import argparse
import contextlib
import sys

from .command import PROG, add_arguments, main

_parser = argparse.ArgumentParser(prog=PROG)
add_arguments(_parser)
with contextlib.suppress(KeyboardInterrupt):
    sys.exit(main(_parser.parse_args()))
