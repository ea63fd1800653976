"""``python -m rfmpose`` is the ``rfmpose`` command."""

import sys

from rfmpose.cli import main

sys.exit(main())
