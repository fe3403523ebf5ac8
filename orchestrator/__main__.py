"""``python -m orchestrator`` is the ``distillflow`` command."""

import sys

from orchestrator.cli import main

sys.exit(main())
