"""`python -m experiments.main [flags]` from a checkout (`make train`): the main job,
`cfjax.experiments.main`."""

import sys

from cfjax.experiments.main import main

if __name__ == "__main__":
    sys.exit(main())
