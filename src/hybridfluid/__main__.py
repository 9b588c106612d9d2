"""``python -m hybridfluid``: the same command line as the ``hybridfluid`` script."""

from hybridfluid.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
