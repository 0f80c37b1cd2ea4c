"""``python3 -m tests.contract [--update]``: compare the public contract with its snapshot, or
write it (see :mod:`.extract`)."""

import sys

from .extract import main

sys.exit(main())
