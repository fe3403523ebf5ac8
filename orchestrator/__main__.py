"""``python -m distillflow.orchestrator`` is the ``distillflow`` command (so is ``python -m distillflow``)."""

import sys

from distillflow.orchestrator.cli import main

sys.exit(main())
