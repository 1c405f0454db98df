"""The main job (`make train`): synthetic data -> stage I -> stage II -> evaluation.

The training loop lands with the issue "Training, sharding, checkpoints, evaluation"; until
then this entry point says so and exits with status 1, as the Foundation issue allows.
"""

from __future__ import annotations

import sys


def main() -> int:
    try:
        from experiments import train  # noqa: F401
    except ImportError:
        print(
            "cfjax: the training job (experiments/train.py) has not landed yet; "
            "`make test` runs the library's tests.",
            file=sys.stderr,
        )
        return 1
    return train.main_job()


if __name__ == "__main__":
    sys.exit(main())
