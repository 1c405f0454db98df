"""`python -m experiments.train <name> [flags]` from a checkout: `cfjax-train`, i.e.
`cfjax.experiments.train`."""

import sys

from cfjax.experiments.train import main

if __name__ == "__main__":
    sys.exit(main())
