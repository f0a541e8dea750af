"""``python -m dgh_avatar.train.cli train|eval ...``, kept for the torchrun command lines that name
this module (scripts/, older notes). The commands live in :mod:`dgh_avatar.commands.train` and
:mod:`dgh_avatar.commands.eval`; ``python -m dgh_avatar.cli train ...`` is the same command."""
import sys

from ..commands.train import module_main as main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
