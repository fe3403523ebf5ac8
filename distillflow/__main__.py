"""``python -m distillflow`` is the ``distillflow`` command."""

import sys

from distillflow.orchestrator.cli import main

sys.exit(main())
