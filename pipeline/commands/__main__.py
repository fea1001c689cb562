"""``python -m pipeline.commands ...`` is ``nerflab ...`` (the form batch jobs spawn)."""

import sys

from pipeline.commands.main import main

sys.exit(main())
