"""``python -m hybridfluid.render RUN_DIR --out ...``: the render command alone."""

import argparse
import sys

from .command import add_arguments, main
from .options import PROG

if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog=PROG)
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
