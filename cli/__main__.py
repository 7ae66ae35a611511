"""``python -m cli``: the ``gnmap`` command."""

import sys

from cli import main

sys.exit(main())
